"""Parameter models of registration and correspondence sampling (pydantic only).

Kept apart from :mod:`~dlfo.registration.methods` and
:mod:`~dlfo.registration.correspondences` so that the configuration tree can embed them
without loading SciPy or Open3D; both modules re-export them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class RegistrationParams(BaseModel):
    """Parameters of scan preparation, the registration back-ends and the quality checks.

    Distances in metres. Defaults suit 16-128 beam spinning LiDARs indoors at 10-20 Hz.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_size_m: float = Field(default=0.25, gt=0.0, description="voxel grid edge v")
    normal_radius_m: float = Field(default=0.5, gt=0.0, description="normal radius (2 v)")
    normal_max_nn: int = Field(default=10, ge=3)
    sensor_origin_m: tuple[float, float, float] | None = Field(
        default=None,
        description="LiDAR position in the body frame (translation of T_body_sensor); set it: "
        "None disables the grazing-incidence test of planar_mask",
    )
    max_surface_variation: float = Field(
        default=0.01, ge=0.0, description="lambda_0 / sum(lambda) above which a voxel is not planar"
    )
    min_line_ratio: float = Field(
        default=0.05, ge=0.0, description="lambda_1 / lambda_2 below which a voxel is a line"
    )
    min_incidence_cos: float = Field(
        default=0.05, ge=0.0, le=1.0, description="min |cos| between normal and viewing ray"
    )
    fpfh_radius_m: float = Field(default=1.25, gt=0.0, description="FPFH radius (5 v)")
    fpfh_max_nn: int = Field(default=100, ge=3)
    fgr_max_correspondence_m: float = Field(default=0.125, gt=0.0, description="0.5 v")
    icp_max_correspondence_m: float = Field(default=0.4, gt=0.0, description="coarse stage")
    icp_max_iterations: int = Field(default=15, ge=1)
    icp_robust_kernel_m: float | None = Field(
        default=0.05, gt=0.0, description="Tukey kernel width of the ICP residuals; None = L2"
    )
    icp_fine_max_correspondence_m: float = Field(default=0.15, gt=0.0)
    icp_fine_robust_kernel_m: float | None = Field(
        default=0.02, gt=0.0, description="Tukey width of the refinement stage; None = no stage"
    )
    icp_fine_max_iterations: int = Field(default=8, ge=1)
    icp_relative_tolerance: float = Field(
        default=1e-5, ge=0.0,
        description="an ICP stage stops once fitness and inlier RMSE change by less than this "
        "fraction in an iteration (open3d's relative_fitness / relative_rmse; its default 1e-6 "
        "ran every stage to its iteration cap for no gain in accuracy on the registration bench)",
    )
    icp_max_source_points: int = Field(
        default=1500, ge=10, description="planar source voxels used by ICP (strided subset)"
    )
    gicp_num_neighbors: int = Field(default=10, ge=3)
    num_threads: int = Field(default=1, ge=1, description="threads for small_gicp")
    eval_distance_m: float = Field(default=0.25, gt=0.0, description="inlier distance for fitness")
    eval_max_points: int = Field(default=1500, ge=10, description="voxels scored (strided subset)")
    min_points: int = Field(default=100, ge=6, description="minimum downsampled points per scan")
    min_fitness: float = Field(default=0.5, ge=0.0, le=1.0)
    reinit_fitness: float = Field(default=0.7, ge=0.0, le=1.0, description="ICP -> FGR fallback")
    max_inlier_rmse_m: float = Field(default=0.03, gt=0.0, description="point-to-plane")
    min_conditioning: float = Field(
        default=0.02, ge=0.0, description="min eigenvalue ratio of the point-to-plane information"
    )
    max_translation_m: float = Field(default=1.0, gt=0.0, description="per-pair plausibility")
    max_rotation_deg: float = Field(default=30.0, gt=0.0, description="per-pair plausibility")


class CorrespondenceParams(BaseModel):
    """Parameters of :func:`sample_correspondences` (distances in metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    pairing: Literal["plane_projection", "nearest_point"] = "plane_projection"
    max_neighbour_distance_m: float = Field(
        default=0.3, gt=0.0, description="max |p - q| to the scan n+1 plane anchor"
    )
    max_plane_distance_m: float = Field(
        default=0.05, gt=0.0, description="max point-to-plane distance of an inlier"
    )
    candidates_per_pair: float = Field(
        default=3.0, ge=1.0, description="candidates evaluated per requested pair per round"
    )
    min_candidates: int = Field(default=256, ge=1)
