"""Seeded renderer of textured street scenes seen by a stereo rig, written in the exact
KITTI odometry and TartanAir v1 layouts (docs/CONVENTIONS.md) so that the readers load it.

The modules of this package, in the order of the pipeline: :mod:`~epidiff.data.render.config`
(:class:`RenderConfig`), :mod:`~epidiff.data.render.textures`, :mod:`~epidiff.data.render.trajectory`,
:mod:`~epidiff.data.render.scene`, :mod:`~epidiff.data.render.raycast`, :mod:`~epidiff.data.render.frames`
(plan and frames, photometry), :mod:`~epidiff.data.render.files` and :mod:`~epidiff.data.render.layouts`
(the KITTI / TartanAir writers).

Ground truth is exact: every depth value is the camera-frame z of the first surface hit by the
pixel-centre ray, and the poses are those the images were rendered from. Photometric
effects (gain, motion blur, sensor noise) come from their own random stream and never change
the geometry.

Camera models (documented choices, all parameters of :class:`RenderConfig`):

- KITTI layout: ``fx = fy = kitti_fx_1241 * W / 1241`` (KITTI's 707.0912 at its 1241 px
  width), ``cx = 601.8873 W / 1241``, ``cy = 183.1104 H / 376`` (KITTI's principal point,
  scaled); baseline ``kitti_baseline_m``; ``P0 = K [I | 0]``, ``P1 = K [I | (-b, 0, 0)]``;
  ``P2 = P0`` and ``P3 = P1`` (the colour images are rendered from the grey cameras' centres);
  ``Tr`` is a nominal velodyne-to-camera transform (no lidar is rendered).
- TartanAir layout: K of the dataset scaled per axis, ``fx = tartanair_fx_640 W / 640``,
  ``fy = tartanair_fx_640 H / 480``, ``cx = W / 2``, ``cy = H / 2`` (exactly the dataset's
  320/320/320/240 at 640x480, the size the reader requires); baseline ``tartanair_baseline_m``.
- Sky pixels (no surface within ``far_m``) get depth ``sky_depth_m``.
"""

from . import config, frames, layouts
from .config import *  # noqa: F403
from .frames import *  # noqa: F403
from .layouts import *  # noqa: F403

#: The package's interface: the public names of its configuration, frame and layout modules.
__all__ = config.__all__ + frames.__all__ + layouts.__all__
