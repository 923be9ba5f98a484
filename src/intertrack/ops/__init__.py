"""Pure tensor functions: neighbours, Chamfer, alignment, rotations, finite differences, meshes."""

from intertrack.ops.align import Similarity, apply_similarity, icp_similarity, similarity_align
from intertrack.ops.knn import (
    KNNResult,
    chamfer_distance,
    chamfer_distance_naive,
    knn,
    knn_naive,
    nearest,
    safe_norm,
)
from intertrack.ops.mesh import (
    BarycentricMap,
    SurfaceSamples,
    face_areas,
    face_normals,
    interpolate_barycentric,
    sample_surface,
    vertex_normals,
)
from intertrack.ops.rotations import (
    axis_angle_to_matrix,
    chordal_mean,
    geodesic_distance,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    random_rotations,
    rotation_6d_to_matrix,
    wrap_angle,
)
from intertrack.ops.splat import (
    edge_distance_map,
    edge_loss,
    owned_points,
    silhouette_loss,
    soft_silhouette,
    soft_silhouette_naive,
    zbuffer_owners,
)
from intertrack.ops.temporal import acceleration, velocity

__all__ = [
    "BarycentricMap",
    "KNNResult",
    "Similarity",
    "SurfaceSamples",
    "acceleration",
    "apply_similarity",
    "axis_angle_to_matrix",
    "chamfer_distance",
    "chamfer_distance_naive",
    "chordal_mean",
    "edge_distance_map",
    "edge_loss",
    "face_areas",
    "face_normals",
    "geodesic_distance",
    "icp_similarity",
    "interpolate_barycentric",
    "knn",
    "knn_naive",
    "matrix_to_axis_angle",
    "matrix_to_rotation_6d",
    "nearest",
    "owned_points",
    "random_rotations",
    "rotation_6d_to_matrix",
    "safe_norm",
    "sample_surface",
    "silhouette_loss",
    "similarity_align",
    "soft_silhouette",
    "soft_silhouette_naive",
    "velocity",
    "vertex_normals",
    "wrap_angle",
    "zbuffer_owners",
]
