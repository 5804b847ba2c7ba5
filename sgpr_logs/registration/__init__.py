"""Registration building blocks of loop verification: per-keyframe verification clouds in bounded
memory (`clouds`), GICP refinement of the node RANSAC's pose with fit measures and an information
matrix (`register`). small_gicp is imported
only inside this package."""

from sgpr_logs.registration.clouds import (
    CloudStats,
    PreparedCloud,
    VerificationClouds,
    build_cloud,
    prepare,
)
from sgpr_logs.registration.options import RegistrationOptions
from sgpr_logs.registration.register import Registration, register_pairs, register_prepared

__all__ = [
    "CloudStats",
    "PreparedCloud",
    "Registration",
    "RegistrationOptions",
    "VerificationClouds",
    "build_cloud",
    "prepare",
    "register_pairs",
    "register_prepared",
]
