"""Old import path of the scene pieces of :mod:`epidiff.data.render` (textures, road and
trajectories, street scene, ray caster); each name is re-exported from its module there."""

from epidiff.data.render.raycast import raycast
from epidiff.data.render.scene import UP, Scene, build_street_scene
from epidiff.data.render.textures import LUMA, PHOTOS, TextureAtlas, build_atlas
from epidiff.data.render.trajectory import Road, car_trajectory, drone_trajectory, make_road, smooth_noise

__all__ = [
    "TextureAtlas",
    "build_atlas",
    "Road",
    "Scene",
    "make_road",
    "build_street_scene",
    "car_trajectory",
    "drone_trajectory",
    "raycast",
    "UP",
    "LUMA",
    "PHOTOS",
    "smooth_noise",
]
