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


def _error(tmp_path, text: str, option: str = "--gt-file") -> str:
    bad = tmp_path / "gt.txt"
    bad.write_text(text)
    with pytest.raises(PoseError) as err:
        read_pose_file(bad, option=option)
    line = err.value.one_line()
    assert "\n" not in line and str(bad) in line and line.endswith(f"(use {option})")
    assert "cloud" not in line  # a ground-truth file's fault is told as such
    return line


ROW = "1 0 0 0 0 0 0 1\n"


def test_pose_file_errors_name_the_file_and_line(tmp_path):
    assert "ground-truth file holds no poses" in _error(tmp_path, "# only a comment\n\n")
    assert "line 2 has 7 columns" in _error(tmp_path, ROW + "2 0 0 0 0 0 1\n")
    assert "line 1 has 5 columns" in _error(tmp_path, "1 2 3 4 5\n")
    assert "line 3 holds a non-finite number" in _error(
        tmp_path, ROW + "2 0 0 0 0 0 0 1\n3 nan 0 0 0 0 0 1\n"
    )
    assert "line 2 holds a non-finite number" in _error(tmp_path, ROW + "2 inf 0 0 0 0 0 1\n")
    back = _error(tmp_path, "# t x y z qx qy qz qw\n2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    assert "line 3: stamp 1 s does not follow the previous one (2 s)" in back and "must increase" in back
    assert "line 2: stamp 1" in _error(tmp_path, ROW + ROW)  # a repeated stamp
    assert "line 1 holds a zero quaternion" in _error(tmp_path, "1 0 0 0 0 0 0 0\n")
    with pytest.raises(PoseError, match="ground-truth file not found"):
        read_pose_file(tmp_path / "nope.txt", option="--gt-file")


def test_a_kitti_matrix_that_is_not_a_rotation_is_an_error(tmp_path):
    good = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    mirror = _error(tmp_path, good + "1 0 0 0 0 1 0 0 0 0 -1 0\n")
    assert "line 2: the 3x3 block is not a rotation (det -1," in mirror and "tolerance 0.001" in mirror
    scaled = _error(tmp_path, good + good + "2 0 0 0 0 2 0 0 0 0 2 0\n")
    assert "line 3:" in scaled and "det 8" in scaled and "max |R^T R - I| 3" in scaled
    # Within the tolerance (a file written with 4 decimals), the nearest rotation is taken.
    q = Rotation.from_euler("z", 0.3).as_matrix()
    near = tmp_path / "near.txt"
    near.write_text(" ".join(f"{v:.4f}" for v in np.c_[q, [1, 2, 3]].ravel()) + "\n")
    table = read_pose_file(near, option="--gt-file")
    assert Rotation.from_quat(table.quaternions[0]).magnitude() == pytest.approx(0.3, abs=1e-4)


def test_real_kitti_pose_files_load(shared_data):
    files = sorted((shared_data / "kitti" / "poses").glob("*.txt"))
    assert files
    for path in files:
        table = read_pose_file(path, option="--gt-file")
        assert table.format == "kitti" and len(table.translations) > 1000
        np.testing.assert_allclose(np.linalg.norm(table.quaternions, axis=1), 1.0, atol=1e-12)


def test_tum_quaternions_are_normalised_and_far_ones_warned(tmp_path, caplog):
    path = tmp_path / "gt.tum"
    path.write_text("1 0 0 0 0 0 0 1.000001\n2 0 0 0 0 0 0 1\n")
    with caplog.at_level("WARNING"):
        read_pose_file(path)
    assert not caplog.records  # a rounding error is no warning
    path.write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 2\n3 0 0 0 1 0 0 1\n")
    with caplog.at_level("WARNING"):
        table = read_pose_file(path)
    np.testing.assert_allclose(np.linalg.norm(table.quaternions, axis=1), 1.0)
    assert "2 quaternions are not unit (line 2: norm 2)" in caplog.text and "column order" in caplog.text


def test_tum_stamps_are_read_to_the_nanosecond(tmp_path):
    path = tmp_path / "gt.tum"
    path.write_text(
        "1700000000.123456789 0 0 0 0 0 0 1\n1700000000.123456790 0 0 0 0 0 0 1\n1.7e9 0 0 0 0 0 0 1\n"
    )
    with pytest.raises(PoseError, match=r"line 3: stamp 1\.7e9 s does not follow"):
        read_pose_file(path)
    path.write_text("1700000000.123456789 0 0 0 0 0 0 1\n1700000000.123456790 0 0 0 0 0 0 1\n")
    assert read_pose_file(path).stamps_ns.tolist() == [1700000000123456789, 1700000000123456790]


def test_a_bad_ground_truth_file_through_detect_speaks_of_the_file(tmp_path):
    from sgpr_logs.pipeline.collect import _named_pose_errors

    msgs = [m for m in sim_messages(n_scans=3)]
    path = write_log(tmp_path / "c.mcap", "mcap", msgs)
    bad = tmp_path / "gt.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 -1 0\n")
    with open_log(path, ReadOptions(gt_file=bad)) as log, pytest.raises(PoseError) as err:
        list(_named_pose_errors(posed_scans(log), path, "/lidar/points"))
    text = err.value.one_line()
    assert text.startswith(f"{bad}: line 1: the 3x3 block is not a rotation") and "cloud" not in text
    assert text.endswith("(use --gt-file)")
