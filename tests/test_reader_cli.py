"""`sgpr-logs info`: the report and one-line errors."""

from __future__ import annotations

import pytest
from reader_log_fixtures import sim_messages, write_log

from sgpr_logs.cli import main


def test_info_reports_topics_roles_and_fields(tmp_path, capsys):
    path = write_log(tmp_path / "s.mcap", "mcap", sim_messages(n_scans=3))
    with pytest.raises(SystemExit) as exc:
        main(["info", str(path)])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "container: mcap" in out
    assert "/lidar/points" in out and "sensor_msgs/PointCloud2" in out
    assert "pose:   topic /odom" in out and "gt:     topic /ground_truth/odom" in out
    assert "label:uint32@16" in out and "frame 'lidar'" in out


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["info", "/no/such.mcap"], "no such file"),
        (["info", "{dir}"], "not a ROS 2 bag"),
        (["info", "{log}", "--cloud-topic", "/nope"], "topic /nope: not in the log"),
    ],
)
def test_info_user_mistakes_are_one_line(tmp_path, capsys, args, expected):
    log = write_log(tmp_path / "s.mcap", "mcap", sim_messages(n_scans=1))
    (tmp_path / "d").mkdir()
    argv = [a.format(dir=tmp_path / "d", log=log) for a in args]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and expected in err and "\n" not in err
