"""Geometry core: rotations, rigid transforms, kNN, farthest point sampling, distances.

The names below are imported on first use (PEP 562), so that a torch-free submodule
(:mod:`equiform.geometry.encodings`) does not import torch through this package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from equiform.lazy import lazy_exports

if TYPE_CHECKING:
    from equiform.geometry.distances import chamfer_distance
    from equiform.geometry.encodings import RotationEncoding, rotation_dim
    from equiform.geometry.neighbors import knn
    from equiform.geometry.normals import (
        NeighborhoodPCA,
        average_neighbor_normals,
        averaged_normal_lengths,
        estimate_normals,
        neighborhood_means,
    )
    from equiform.geometry.rotations import (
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
        yaw_rotation,
    )
    from equiform.geometry.sampling import (
        FpsBackend,
        farthest_point_sample,
        gather_points,
    )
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

# public name -> the module that defines it
_LAZY = {
    "FpsBackend": "equiform.geometry.sampling",
    "NeighborhoodPCA": "equiform.geometry.normals",
    "RotationEncoding": "equiform.geometry.encodings",
    "apply_rigid": "equiform.geometry.transforms",
    "apply_rotation": "equiform.geometry.transforms",
    "average_neighbor_normals": "equiform.geometry.normals",
    "averaged_normal_lengths": "equiform.geometry.normals",
    "axis_angle_from_matrix": "equiform.geometry.rotations",
    "chamfer_distance": "equiform.geometry.distances",
    "compose_rigid": "equiform.geometry.transforms",
    "encode_matrix": "equiform.geometry.rotations",
    "estimate_normals": "equiform.geometry.normals",
    "farthest_point_sample": "equiform.geometry.sampling",
    "from_homogeneous": "equiform.geometry.transforms",
    "gather_points": "equiform.geometry.sampling",
    "invert_rigid": "equiform.geometry.transforms",
    "knn": "equiform.geometry.neighbors",
    "matrix_from": "equiform.geometry.rotations",
    "matrix_from_axis_angle": "equiform.geometry.rotations",
    "matrix_from_quat_wxyz": "equiform.geometry.rotations",
    "matrix_from_quat_xyzw": "equiform.geometry.rotations",
    "matrix_from_rot6d": "equiform.geometry.rotations",
    "neighborhood_means": "equiform.geometry.normals",
    "quat_wxyz_from_matrix": "equiform.geometry.rotations",
    "quat_xyzw_from_matrix": "equiform.geometry.rotations",
    "random_rotation": "equiform.geometry.rotations",
    "random_yaw_rotation": "equiform.geometry.rotations",
    "rot6d_from_matrix": "equiform.geometry.rotations",
    "rotation_dim": "equiform.geometry.encodings",
    "to_homogeneous": "equiform.geometry.transforms",
    "yaw_rotation": "equiform.geometry.rotations",
}


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)
