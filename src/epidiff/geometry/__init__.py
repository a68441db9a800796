"""Numerical core: rigid transforms, epipolar geometry, solvers, stereo lifting and graphs.

Depends on numpy / torch / scipy / cv2 only (ARCHITECTURE layering).
"""

from .epipolar import (
    epipolar_line_projection,
    essential_from_Rt,
    fundamental_from_essential,
    fundamental_from_motion,
    normalize_with_K,
    sampson_distance,
    skew,
    to_homogeneous,
)
from .precision import exact_float, exact_geometry
from .refine import refine_essential, robust_sampson_cost
from .graph import edges_to_mask, knn_graph, mst_edges, steiner_graph
from .se3 import (
    R_to_quat_xyzw,
    invert_T,
    make_T,
    orthonormalize,
    point_transform,
    quat_xyzw_to_R,
    relative_pose,
    rotation_angle_deg,
    so3_exp,
)
from .solvers import (
    decompose_essential,
    hartley_normalization,
    project_to_essential,
    project_to_essential_torch,
    recover_pose,
    safe_svd,
    triangulate,
    weighted_eight_point,
    weighted_eight_point_torch,
)
from .stereo import SGBMConfig, depth_from_disparity, fill_disparity_holes, lift_keypoints, sgbm_disparity

__all__ = [
    "R_to_quat_xyzw",
    "SGBMConfig",
    "decompose_essential",
    "depth_from_disparity",
    "edges_to_mask",
    "epipolar_line_projection",
    "essential_from_Rt",
    "exact_float",
    "exact_geometry",
    "fill_disparity_holes",
    "fundamental_from_essential",
    "fundamental_from_motion",
    "hartley_normalization",
    "invert_T",
    "knn_graph",
    "lift_keypoints",
    "make_T",
    "mst_edges",
    "normalize_with_K",
    "orthonormalize",
    "point_transform",
    "project_to_essential",
    "project_to_essential_torch",
    "quat_xyzw_to_R",
    "recover_pose",
    "relative_pose",
    "rotation_angle_deg",
    "safe_svd",
    "sampson_distance",
    "sgbm_disparity",
    "skew",
    "so3_exp",
    "refine_essential",
    "robust_sampson_cost",
    "steiner_graph",
    "to_homogeneous",
    "triangulate",
    "weighted_eight_point",
    "weighted_eight_point_torch",
]
