"""Robust pose-graph optimisation (sgpr_logs.posegraph): the ATE of a drifting simulated drive
falls at least 5x with true loops, still does with 10 % wrong loops injected, and GNC flags at
least 90 % of the injected ones; the alignment is evo's and matches a brute-force minimum."""

from __future__ import annotations

import numpy as np
import pytest
from posegraph_drives import odometry_edges, simulated_drive, true_loop_pairs, true_loops, wrong_loops
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sgpr_logs.errors import ConfigError
from sgpr_logs.posegraph.alignment import ate_rmse, umeyama
from sgpr_logs.posegraph.options import OptimizeOptions
from sgpr_logs.posegraph.solve import solve

ROUTE = ("loop-ccw", "excursion", "loop-cw", "loop-ccw")


@pytest.fixture(scope="module")
def drive():
    return simulated_drive(3500, 1e9, keyframe_m=3.0, route=ROUTE)


@pytest.fixture(scope="module")
def loops(drive):
    rng = np.random.default_rng(12)
    true = true_loops(drive, true_loop_pairs(drive, every=3), rng)
    return true, wrong_loops(drive, round(0.1 * len(true)), rng)


def _trajectory(rng: np.random.Generator, n: int = 60) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", np.cumsum(rng.normal(0, 0.05, n))[:, None]).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0, 1.0, (n, 3)), axis=0)
    return T


def test_umeyama_recovers_a_known_motion_and_scale() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0, 10, (50, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    t = np.array([5.0, -3.0, 1.0])
    R1, t1, c1 = umeyama(x, x @ R.T + t)
    assert np.allclose(R1, R, atol=1e-9) and np.allclose(t1, t, atol=1e-9) and c1 == 1.0
    R2, t2, c2 = umeyama(x, 2.5 * x @ R.T + t, with_scale=True)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-9) and c2 == pytest.approx(2.5)
    ref = _trajectory(rng)
    moved = ref.copy()
    moved[:, :3, 3] = (ref[:, :3, 3] - t) @ R  # the same trajectory in another frame
    assert ate_rmse(moved, ref) < 1e-9


def test_ate_is_the_minimum_over_every_rigid_alignment() -> None:
    """Brute force: minimise the RMSE over the 6 parameters of a rigid motion from several starts."""
    rng = np.random.default_rng(2)
    ref = _trajectory(rng)
    est = ref.copy()
    est[:, :3, 3] = ref[:, :3, 3] @ Rotation.from_rotvec([0.1, 0.2, 1.0]).as_matrix().T + [3, 4, 5]
    est[:, :3, 3] += rng.normal(0, 0.5, (len(ref), 3))
    p_est, p_ref = est[:, :3, 3], ref[:, :3, 3]

    def rmse(v: np.ndarray) -> float:
        moved = p_est @ Rotation.from_rotvec(v[:3]).as_matrix().T + v[3:]
        return float(np.sqrt(((p_ref - moved) ** 2).sum(axis=1).mean()))

    best = min(minimize(rmse, np.r_[rng.normal(0, 1.5, 3), 0, 0, 0], method="Powell").fun for _ in range(8))
    assert ate_rmse(est, ref) == pytest.approx(best, rel=1e-5)
    assert ate_rmse(est, ref) < rmse(np.zeros(6))


def test_the_drive_drifts_over_one_percent(drive, loops) -> None:
    assert drive.drift() >= 0.01
    assert len(loops[0]) >= 20 and len(loops[1]) >= 2


def test_true_loops_cut_the_ate_five_times(drive, loops) -> None:
    true, _ = loops
    s = solve(drive.odom, odometry_edges(drive), true, OptimizeOptions())
    before, after = ate_rmse(drive.odom, drive.gt), ate_rmse(s.poses, drive.gt)
    assert before / after >= 5.0, (before, after)
    assert s.kept.all() and np.allclose(s.weights, 1.0)
    assert (s.chi2_after < s.chi2_before).mean() > 0.9  # the loops agree with the solution


def test_gnc_rejects_injected_wrong_loops(drive, loops) -> None:
    true, wrong = loops
    s = solve(drive.odom, odometry_edges(drive), true + wrong, OptimizeOptions(method="gnc"))
    before, after = ate_rmse(drive.odom, drive.gt), ate_rmse(s.poses, drive.gt)
    assert before / after >= 5.0, (before, after)
    flagged = ~s.kept[len(true) :]
    assert flagged.mean() >= 0.9
    assert (~s.kept[: len(true)]).mean() <= 0.05  # true loops are kept
    assert np.all((s.weights >= 0) & (s.weights <= 1))


def test_least_squares_keeps_wrong_loops_and_bends(drive, loops) -> None:
    """The reason for a robust method: without one, the same wrong loops ruin the trajectory."""
    true, wrong = loops
    s = solve(drive.odom, odometry_edges(drive), true + wrong, OptimizeOptions(method="none"))
    assert s.kept.all()
    assert ate_rmse(s.poses, drive.gt) > 3 * ate_rmse(
        solve(drive.odom, odometry_edges(drive), true, OptimizeOptions(method="none")).poses, drive.gt
    )


@pytest.mark.parametrize("method", ["cauchy", "huber", "dcs"])
def test_kernels_report_their_weight_at_the_solution(drive, loops, method) -> None:
    true, _ = loops
    s = solve(drive.odom, odometry_edges(drive), true, OptimizeOptions(method=method))
    assert np.all((s.weights > 0) & (s.weights <= 1))
    assert s.kept.mean() > 0.9  # true loops, small residuals at the solution
    assert ate_rmse(s.poses, drive.gt) < ate_rmse(drive.odom, drive.gt) / 5


def test_no_loops_gives_the_odometry(drive) -> None:
    s = solve(drive.odom, odometry_edges(drive), [], OptimizeOptions())
    assert np.allclose(s.poses, drive.odom, atol=1e-6)
    assert len(s.kept) == 0


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"method": "ransac"}, "--method"),
        ({"inlier_probability": 1.0}, "--inlier-probability"),
        ({"max_iterations": 0}, "--max-iterations"),
        ({"kept_weight": 0.0}, "--kept-weight"),
    ],
)
def test_bad_options_name_their_flag(kwargs, option) -> None:
    with pytest.raises(ConfigError) as err:
        OptimizeOptions(**kwargs)
    assert option in err.value.one_line() and "\n" not in err.value.one_line()
