"""The pose of the LiDAR at each scan stamp: pose streams, TF chains and static extrinsics.

The log is read once: pose and TF samples are kept in growing arrays (about 60 bytes a sample)
while each cloud waits, undecoded, until the pose streams have passed its stamp. A pose is
interpolated between its two neighbouring samples (linear translation, slerp rotation); a scan
outside a stream's time range by more than `ReadOptions.pose_tolerance_s` is skipped with a
warning, never extrapolated.
"""

from sgpr_logs.keyframes import ScanFilter
from sgpr_logs.sync.stream import posed_scans
from sgpr_logs.sync.tf_tree import TfTree
from sgpr_logs.sync.track import PoseTrack

__all__ = ["PoseTrack", "ScanFilter", "TfTree", "posed_scans"]
