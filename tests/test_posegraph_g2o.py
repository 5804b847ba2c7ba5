"""g2o and GTSAM conventions: the information block orders (g2o EDGE_SE3:QUAT translation first,
GTSAM's Pose3 tangent rotation first) and a round trip: posegraph.g2o as the project writes it,
read by `optimize`'s reader, gives the poses, edges and information `gtsam.readG2o` gives, and
the same optimum."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from posegraph_drives import simulated_drive, true_loop_pairs, true_loops, write_results_folder

from sgpr_logs.posegraph.options import OptimizeOptions
from sgpr_logs.posegraph.results_graph import read_results_graph
from sgpr_logs.posegraph.solve import solve
from sgpr_logs.writers.g2o import from_g2o_information, to_g2o_information


def _spd(rng: np.random.Generator, scale: np.ndarray) -> np.ndarray:
    """A full (coupled) symmetric positive definite 6x6 information matrix."""
    A = rng.normal(0, 0.3, (6, 6))
    return np.diag(scale) + A @ A.T


def test_the_blocks_swap_and_nothing_else() -> None:
    info = np.arange(36, dtype=float).reshape(6, 6)
    info = info + info.T
    g = from_g2o_information(info)
    assert np.array_equal(g[:3, :3], info[3:, 3:])  # rotation block first in GTSAM
    assert np.array_equal(g[3:, 3:], info[:3, :3])  # translation block second
    assert np.array_equal(g[:3, 3:], info[3:, :3])  # the coupling moves with them
    assert np.array_equal(to_g2o_information(g), info)


def test_a_translation_error_is_weighed_by_the_g2o_translation_block() -> None:
    """What the orders mean: in GTSAM, an error of pure translation costs d^T I_tt d / 2 with I_tt
    the g2o file's first block; a pure rotation, its second."""
    info = np.diag([100.0, 200.0, 300.0, 1000.0, 2000.0, 3000.0])  # g2o order: t, then r
    noise = gtsam.noiseModel.Gaussian.Information(from_g2o_information(info))
    f = gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(), noise)
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3())
    v.insert(1, gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.1, 0.0])))
    assert f.error(v) == pytest.approx(0.5 * 200.0 * 0.1**2, rel=1e-9)
    v.update(1, gtsam.Pose3(gtsam.Rot3.Rz(0.01), np.zeros(3)))
    assert f.error(v) == pytest.approx(0.5 * 3000.0 * 0.01**2, rel=1e-6)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    rng = np.random.default_rng(5)
    drive = simulated_drive(3501, 1e9, keyframe_m=6.0, route=("loop-ccw", "excursion", "loop-cw"))
    loops = true_loops(drive, true_loop_pairs(drive, every=4), rng)
    odo, loop = _spd(rng, np.r_[[100.0] * 3, [1000.0] * 3]), _spd(rng, np.r_[[10.0] * 3, [100.0] * 3])
    out = write_results_folder(
        tmp_path_factory.mktemp("g2o") / "drive.sgpr",
        drive,
        loops,
        odometry_information=odo,
        loop_information=loop,
    )
    return out, len(loops)


def test_round_trip_against_gtsam_read_g2o(folder) -> None:
    out, n_loops = folder
    g = read_results_graph(out)
    graph, initial = gtsam.readG2o(str(out / "posegraph.g2o"), True)
    assert initial.size() == len(g.poses) and n_loops > 3
    for k, T in enumerate(g.poses):
        assert np.allclose(initial.atPose3(k).matrix(), T, atol=1e-9)
    edges = g.odometry + g.loops
    assert graph.size() == len(edges) and len(g.loops) == n_loops
    for k, e in enumerate(edges):
        f = graph.at(k)
        assert f.keys() == [e.i, e.j]
        assert np.allclose(f.measured().matrix(), e.T_ij, atol=1e-9)
        assert np.allclose(f.noiseModel().information(), from_g2o_information(e.information), rtol=1e-6)
    assert not np.allclose(g.loops[0].information[:3, :3], g.loops[0].information[3:, 3:])  # blocks differ


def test_same_optimum_as_the_graph_gtsam_reads(folder) -> None:
    out, _ = folder
    g = read_results_graph(out)
    graph, initial = gtsam.readG2o(str(out / "posegraph.g2o"), True)
    graph.add(gtsam.PriorFactorPose3(0, initial.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    oracle = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    ours = solve(g.poses, g.odometry, g.loops, OptimizeOptions(method="none")).poses
    for k, T in enumerate(ours):
        assert np.allclose(oracle.atPose3(k).matrix(), T, atol=1e-6)
