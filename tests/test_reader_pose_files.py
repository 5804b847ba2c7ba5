"""TUM and KITTI pose files as pose / ground-truth sources."""

from __future__ import annotations

import numpy as np
import pytest
from reader_log_fixtures import sim_messages, write_log
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import PoseError
from sgpr_logs.reader import ReadOptions, open_log
from sgpr_logs.reader.pose_files import read_pose_file
from sgpr_logs.sync import posed_scans

T0 = 1_700_000_000_000_000_000


def test_tum_file_interpolated_at_scan_stamps(tmp_path):
    msgs = [m for m in sim_messages(n_scans=3) if m.topic == "/lidar/points"]
    path = write_log(tmp_path / "c.mcap", "mcap", msgs)
    stamps = np.arange(0, 0.6, 0.05)
    q = Rotation.from_euler("z", stamps[:, None]).as_quat()
    rows = [
        f"{T0 * 1e-9 + t:.6f} {10 * t} 0 0 {a} {b} {c} {d}" for t, (a, b, c, d) in zip(stamps, q, strict=True)
    ]
    tum = tmp_path / "poses.tum"
    tum.write_text("# t x y z qx qy qz qw\n" + "\n".join(rows) + "\n")
    with open_log(path, ReadOptions(pose_file=tum, gt_file=tum)) as log:
        assert log.roles.pose_source == "file"
        out = list(posed_scans(log))
    assert len(out) == 3
    for ps in out:
        t = (ps.scan.stamp_ns - T0) * 1e-9
        # TUM stamps are float seconds: microsecond rounding only.
        np.testing.assert_allclose(ps.pose[0, 3], 10 * t, atol=1e-4)
        np.testing.assert_allclose(Rotation.from_matrix(ps.pose[:3, :3]).as_euler("xyz")[2], t, atol=1e-5)
        np.testing.assert_allclose(ps.gt_pose, ps.pose)


def test_kitti_file_matched_by_scan_index(tmp_path):
    msgs = [m for m in sim_messages(n_scans=3) if m.topic == "/lidar/points"]
    path = write_log(tmp_path / "c.mcap", "mcap", msgs)
    kitti = tmp_path / "00.txt"
    kitti.write_text("\n".join(f"1 0 0 {i} 0 1 0 0 0 0 1 {-i}" for i in range(2)) + "\n")
    with open_log(path, ReadOptions(pose_file=kitti)) as log:
        out = list(posed_scans(log))
    assert [ps.scan.index for ps in out] == [0, 1]  # the third scan has no line: skipped
    np.testing.assert_allclose(out[1].pose[:3, 3], [1, 0, -1])


def test_bad_pose_files(tmp_path):
    with pytest.raises(PoseError, match="not found"):
        read_pose_file(tmp_path / "nope.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(PoseError, match="8 columns"):
        read_pose_file(bad, option="--gt-file")
    bad.write_text("1 2 three 4 5 6 7 8\n")
    with pytest.raises(PoseError, match="line 1"):
        read_pose_file(bad)
