"""Procedural town + rotating LiDAR simulator: labelled drives with revisits, written as MCAP or
ROS 1 bag logs, or streamed in-process."""

from sgpr_logs.simulation.drive import DriveConfig
from sgpr_logs.simulation.lidar import LidarConfig
from sgpr_logs.simulation.simulator import (
    T_BASE_LIDAR,
    SimConfig,
    SimScan,
    SimSummary,
    World,
    build_world,
    simulate,
    simulate_scans,
)
from sgpr_logs.simulation.town import TownConfig

__all__ = [
    "T_BASE_LIDAR",
    "DriveConfig",
    "LidarConfig",
    "SimConfig",
    "SimScan",
    "SimSummary",
    "TownConfig",
    "World",
    "build_world",
    "simulate",
    "simulate_scans",
]
