"""Simulator logs: determinism, topics and frames, read-back through the project's reader, CLI."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest

from sgpr_logs.simulation import (
    T_BASE_LIDAR,
    DriveConfig,
    LidarConfig,
    SimConfig,
    TownConfig,
    build_world,
    simulate,
    simulate_scans,
)


def tiny(seed: int = 3, **kw) -> SimConfig:
    """A sensor and drive small enough for unit tests (a few dozen thin sweeps)."""
    return SimConfig(
        seed=seed,
        lidar=LidarConfig(beams=8, columns=256, rate_hz=2.0),
        drive=DriveConfig(length_m=40.0),
        **kw,
    )


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("sim")
    paths = {"mcap": out / "a.mcap", "mcap2": out / "b.mcap", "bag": out / "a.bag", "bag2": out / "b.bag"}
    simulate(tiny(), paths["mcap"])
    simulate(tiny(), paths["mcap2"])
    simulate(tiny(), paths["bag"], fmt="bag")
    simulate(tiny(), paths["bag2"], fmt="bag")
    return paths


def test_same_seed_same_bytes(logs, tmp_path):
    assert logs["mcap"].read_bytes() == logs["mcap2"].read_bytes()
    assert logs["bag"].read_bytes() == logs["bag2"].read_bytes()
    other = tmp_path / "c.mcap"
    simulate(tiny(seed=4), other)
    assert other.read_bytes() != logs["mcap"].read_bytes()


def test_no_partial_file_left(logs):
    assert not list(logs["mcap"].parent.glob(".*.partial"))


def test_mcap_topics_types_frames_and_stamps(logs):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    world = build_world(tiny())
    n_scans = len(world.drive.scan_index)
    n_poses = len(world.drive.pose_stamps_ns)
    with open(logs["mcap"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        types = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert types == {
            "/lidar/points": "sensor_msgs/msg/PointCloud2",
            "/odom": "nav_msgs/msg/Odometry",
            "/ground_truth/odom": "nav_msgs/msg/Odometry",
            "/tf": "tf2_msgs/msg/TFMessage",
            "/tf_static": "tf2_msgs/msg/TFMessage",
        }
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        assert counts == {
            "/lidar/points": n_scans,
            "/odom": n_poses,
            "/ground_truth/odom": n_poses,
            "/tf": n_poses,
            "/tf_static": 1,
        }
        seen = set()
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            stamp = msg.transforms[0].header.stamp if channel.topic.startswith("/tf") else msg.header.stamp
            assert stamp.sec * 1_000_000_000 + stamp.nanosec == message.log_time  # header = log time
            if channel.topic == "/lidar/points" and "cloud" not in seen:
                seen.add("cloud")
                assert msg.header.frame_id == "lidar"
                assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
                    ("x", 0, 7),
                    ("y", 4, 7),
                    ("z", 8, 7),
                    ("intensity", 12, 7),
                    ("label", 16, 6),
                ]
                assert msg.point_step == 20 and msg.width * 20 == len(msg.data)
            elif channel.topic == "/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
            elif channel.topic == "/ground_truth/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("map", "base_link")
            elif channel.topic == "/tf":
                t = msg.transforms[0]
                assert (t.header.frame_id, t.child_frame_id) == ("odom", "base_link")
            elif channel.topic == "/tf_static":
                t = msg.transforms[0]
                assert (t.header.frame_id, t.child_frame_id) == ("base_link", "lidar")
                tr = t.transform.translation
                assert np.allclose([tr.x, tr.y, tr.z], T_BASE_LIDAR[:3, 3])
    assert not np.allclose(T_BASE_LIDAR, np.eye(4))


@pytest.mark.parametrize("fmt", ["mcap", "bag"])
def test_read_back_through_project_reader(logs, fmt):
    from sgpr_logs.reader import ReadOptions, open_log
    from sgpr_logs.sync import posed_scans

    cfg = tiny()
    expected = list(simulate_scans(cfg))
    log = open_log(logs[fmt], ReadOptions())
    info = log.info()
    assert info.roles.cloud_topic == "/lidar/points"
    assert info.roles.gt_topic == "/ground_truth/odom"
    got = list(posed_scans(log))
    assert len(got) == len(expected)
    for ps, ex in zip(got, expected, strict=True):
        assert ps.scan.stamp_ns == ex.stamp_ns == ps.scan.log_time_ns
        assert ps.scan.frame_id == "lidar"
        np.testing.assert_array_equal(ps.scan.xyz, ex.xyz)
        np.testing.assert_array_equal(ps.scan.labels, ex.labels)
        np.testing.assert_allclose(ps.gt_pose, ex.T_map_lidar, atol=1e-6)
        np.testing.assert_allclose(ps.pose, ex.T_odom_lidar, atol=1e-6)


def test_iterator_matches_world_and_labels_are_semantickitti():
    cfg = tiny()
    world = build_world(cfg)
    scans = list(simulate_scans(cfg))
    assert [s.stamp_ns for s in scans] == world.scan_stamps_ns.tolist()
    np.testing.assert_allclose(np.stack([s.T_map_lidar for s in scans]), world.scan_poses())
    allowed = {10, 11, 18, 20, 30, 40, 44, 48, 49, 50, 51, 52, 70, 71, 72, 80, 81, 99, 252, 258, 259}
    for s in scans:
        assert s.xyz.dtype == np.float32 and s.labels.dtype == np.uint32 and np.isfinite(s.xyz).all()
        assert set(np.unique(s.labels & 0xFFFF).tolist()) <= allowed
        r = np.linalg.norm(s.xyz, axis=1)
        assert r.max() <= cfg.lidar.max_range_m + 0.2 and r.min() >= cfg.lidar.min_range_m - 0.2
    vehicles = np.concatenate([s.labels[np.isin(s.labels & 0xFFFF, [10, 252])] for s in scans])
    assert (vehicles >> 16).min() > 0  # vehicles carry instance ids


def test_quantize_and_occlusion():
    cfg = tiny()
    q = SimConfig(
        seed=cfg.seed,
        lidar=LidarConfig(beams=8, columns=256, rate_hz=2.0, quantize_m=1 / 64),
        drive=cfg.drive,
    )
    s = next(simulate_scans(q))
    assert np.allclose(s.xyz * 64, np.round(s.xyz * 64))
    occ = SimConfig(
        seed=cfg.seed, lidar=LidarConfig(beams=8, columns=256, rate_hz=2.0, occlusion_deg=90), drive=cfg.drive
    )
    s = next(simulate_scans(occ))
    az = np.degrees(np.arctan2(s.xyz[:, 1], s.xyz[:, 0]))
    assert (np.abs(az) > 135 + 1).sum() == 0  # nothing seen in the 90 degrees behind the sensor


def test_cli_writes_log_and_preview(tmp_path, capsys):
    from sgpr_logs.cli import main

    out, png = tmp_path / "x.bag", tmp_path / "p.png"
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "simulate",
                "-o",
                str(out),
                "--beams",
                "8",
                "--columns",
                "256",
                "--rate",
                "2",
                "--length",
                "30",
                "--preview",
                str(png),
                "--seed",
                "5",
            ]
        )
    assert exc.value.code in (0, None)
    assert out.read_bytes()[:13] == b"#ROSBAG V2.0\n"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "scans" in capsys.readouterr().err  # status lines on stderr: stdout is for data


@pytest.mark.parametrize(
    "args",
    [
        ["--label-noise", "2"],
        ["--format", "zip"],
        ["--block-size", "ten"],
        ["--route", "loop-ccw,fly"],
        ["--loop-blocks", "0x0"],
        ["--loop-blocks", "9x9"],
        ["--block-size", "20-100000"],
        ["--range-noise", "-1"],
        ["--seed", "-5"],
        ["--town-seed", "-1"],
        ["--occlusion-deg", "400"],
        ["--dropout", "1"],
        ["--aliasing", "1.5"],
        ["--aliasing", "-0.1"],
    ],
)
def test_cli_bad_options_exit_2(tmp_path, capsys, args):
    from sgpr_logs.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["simulate", "-o", str(tmp_path / "x.mcap"), "--length", "20", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert f"(use {args[0]})" in err or f"(use {args[0]} or" in err
    assert not (tmp_path / "x.mcap").exists()


def test_cli_defaults_are_library_defaults():
    from sgpr_logs.cli.simulate_command import simulate_command

    p = inspect.signature(simulate_command).parameters
    lc, dc = LidarConfig(), DriveConfig()
    assert p["beams"].default == lc.beams and p["columns"].default == lc.columns
    assert p["rate"].default == lc.rate_hz and p["max_range"].default == lc.max_range_m
    assert (p["fov_up"].default, p["fov_down"].default) == (lc.fov_up_deg, lc.fov_down_deg)
    assert p["range_noise"].default == lc.range_noise_m and p["dropout"].default == lc.dropout
    assert p["length"].default == dc.length_m and p["speed"].default == dc.speed_mps
    assert p["aliasing"].default == TownConfig().repeated_block_share


def test_sample_log_readme_command_matches_sample_log():
    """The committed sample log exists, is small, and its README names the command that made it."""
    root = Path(__file__).resolve().parents[1] / "sample_logs"
    log = root / "town.mcap"
    if not log.exists():
        pytest.skip("sample log not generated")
    assert log.stat().st_size < 21 * 1024 * 1024
    text = (root / "README.md").read_text()
    assert "sgpr-logs simulate -o sample_logs/town.mcap" in text
