"""Geometry core: rotations, rigid transforms, kNN, farthest point sampling, distances."""

from equiform.geometry.distances import chamfer_distance
from equiform.geometry.neighbors import knn
from equiform.geometry.normals import (
    NeighborhoodPCA,
    average_neighbor_normals,
    averaged_normal_lengths,
    estimate_normals,
    neighborhood_means,
)
from equiform.geometry.rotations import (
    RotationEncoding,
    axis_angle_from_matrix,
    encode_matrix,
    matrix_from,
    matrix_from_axis_angle,
    matrix_from_quat_wxyz,
    matrix_from_quat_xyzw,
    matrix_from_rot6d,
    quat_wxyz_from_matrix,
    quat_xyzw_from_matrix,
    random_rotation,
    random_yaw_rotation,
    rot6d_from_matrix,
    rotation_dim,
    yaw_rotation,
)
from equiform.geometry.sampling import FpsBackend, farthest_point_sample, gather_points
from equiform.geometry.transforms import (
    apply_rigid,
    apply_rotation,
    compose_rigid,
    from_homogeneous,
    invert_rigid,
    to_homogeneous,
)

__all__ = [
    "FpsBackend",
    "NeighborhoodPCA",
    "RotationEncoding",
    "apply_rigid",
    "apply_rotation",
    "average_neighbor_normals",
    "averaged_normal_lengths",
    "axis_angle_from_matrix",
    "chamfer_distance",
    "compose_rigid",
    "encode_matrix",
    "estimate_normals",
    "farthest_point_sample",
    "from_homogeneous",
    "gather_points",
    "invert_rigid",
    "knn",
    "matrix_from",
    "matrix_from_axis_angle",
    "matrix_from_quat_wxyz",
    "matrix_from_quat_xyzw",
    "matrix_from_rot6d",
    "neighborhood_means",
    "quat_wxyz_from_matrix",
    "quat_xyzw_from_matrix",
    "random_rotation",
    "random_yaw_rotation",
    "rot6d_from_matrix",
    "rotation_dim",
    "to_homogeneous",
    "yaw_rotation",
]
