"""Options of the verification clouds and their registration, in one frozen dataclass. The values a
user sets live in the config tree (`verification.registration_*`, one definition: the defaults
below are read from it, `from_config` builds the options of a run). Defaults measured on real
KITTI HDL-64E scans, see benchmarks/bench_registration.py and tests/test_registration_real.py."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sgpr_logs.config.sections import VerificationConfig
from sgpr_logs.errors import ConfigError

_TREE = VerificationConfig.model_fields


def _tree(name: str):
    return _TREE[name].default


@dataclass(frozen=True)
class RegistrationOptions:
    """Why each default:

    - `voxel_m` 0.4: the grid a keyframe's points are averaged on; finer adds points, not accuracy.
    - `max_points` 5000: a KITTI scan gives 10,000-14,500 voxels at 0.4 m; over the cap the grid is
      coarsened (to 0.6-0.8 m there) rather than thinned at random, because random thinning leaves
      holes that read as missing overlap (self-overlap 0.76 at 3000 random points, 0.98 on a
      coarser grid with 3900). GICP cost grows linearly with the points.
    - `covariance_neighbors` 10: small_gicp's own default for its preprocessing.
    - `max_correspondence_m` 1.0: pairs farther apart after each step are not matched; 1 m covers
      the node RANSAC's error (about 0.5 m, 5 degrees) near the sensor, where GICP locks on first.
    - `overlap_radius_m` 0.5: a point overlaps when the other cloud has a point this close after
      alignment; about the grid spacing after coarsening, so that a scan against itself reads ~1.
    - `max_iterations` 20, `rotation_eps_rad` 0.1 degree, `translation_eps_m` 1 mm: small_gicp's
      defaults; its convergence test is on the step, not the cost. From 0.5 m / 5 degrees off the
      real scans converge in 4-9 steps, from 1 m / 10 degrees in at most 13; a wrong place runs to
      the cap, so the cap is most of what a rejected hypothesis costs.
    - `information_scale` 0.64: the information matrix is small_gicp's Hessian times this (see
      `Registration.information`), so that the loops' pose errors on the simulator's validation
      drives have chi2(6)'s median Mahalanobis distance (benchmarks/calibrate_confidence.py).
    - `min_points` 50: fewer points cannot pin six degrees of freedom; such pairs are not tried.
    - `num_threads` 1: small_gicp's OpenMP threads inside one registration. One thread is
      reproducible to the bit; with more, small_gicp sums the Hessian per thread under a guided
      schedule, so poses differ run to run in the last digits (written CSVs would too). The
      pipeline forks workers per shortlist already, so threads inside would compete with them.
    """

    voxel_m: float = _tree("registration_voxel_m")
    max_points: int = _tree("registration_max_points")
    covariance_neighbors: int = 10
    max_correspondence_m: float = _tree("registration_max_correspondence_m")
    overlap_radius_m: float = _tree("registration_overlap_radius_m")
    max_iterations: int = _tree("registration_iterations")
    rotation_eps_rad: float = math.radians(0.1)
    translation_eps_m: float = 1e-3
    information_scale: float = _tree("registration_information_scale")
    min_points: int = 50
    num_threads: int = 1

    @classmethod
    def from_config(cls, verification: VerificationConfig) -> RegistrationOptions:
        """The options a run's `verification` section sets (the rest at their defaults)."""
        return cls(
            voxel_m=verification.registration_voxel_m,
            max_points=verification.registration_max_points,
            max_correspondence_m=verification.registration_max_correspondence_m,
            overlap_radius_m=verification.registration_overlap_radius_m,
            max_iterations=verification.registration_iterations,
            information_scale=verification.registration_information_scale,
        )

    def __post_init__(self) -> None:
        positive = {
            "voxel_m": self.voxel_m,
            "max_correspondence_m": self.max_correspondence_m,
            "overlap_radius_m": self.overlap_radius_m,
            "rotation_eps_rad": self.rotation_eps_rad,
            "translation_eps_m": self.translation_eps_m,
            "information_scale": self.information_scale,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"registration option {name} must be a positive number, got {value}")
        counts = {
            "max_points": self.max_points,
            "covariance_neighbors": self.covariance_neighbors,
            "max_iterations": self.max_iterations,
            "min_points": self.min_points,
            "num_threads": self.num_threads,
        }
        for name, count in counts.items():
            if count < 1:
                raise ConfigError(f"registration option {name} must be at least 1, got {count}")
        if self.covariance_neighbors < 5:
            raise ConfigError("registration option covariance_neighbors must be at least 5 (small_gicp)")
