"""`optimize` on a larger simulated drive: ATE before / after and the share of injected wrong
loops the robust method rejects, through a whole results folder (written as detect writes one,
then `optimize_results`, as `sgpr-logs optimize` runs it).

    python benchmarks/bench_optimize.py                                   # seed 3600, 5 km, 1 m keyframes
    python benchmarks/bench_optimize.py --length 2000 --wrong-share 0.2 --methods gnc,cauchy,none

The drive is the simulator's (its ground truth and drifting odometry, no rays cast); true loops
come from the ground truth (every `--every`-th revisiting keyframe, its nearest earlier keyframe
within 3 m and 30 s back, measured with 0.05 m / 0.2 deg noise); wrong loops join keyframes at
least 20 m apart with a measurement that says they are one place (tests/posegraph_drives.py).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from posegraph_drives import simulated_drive, true_loop_pairs, true_loops, write_results_folder, wrong_loops

from sgpr_logs.posegraph import OptimizeOptions, optimize_results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=3600)
    ap.add_argument("--length", type=float, default=5000.0, help="metres of drive (default route)")
    ap.add_argument("--keyframe-m", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=5, help="one true loop per this many revisiting keyframes")
    ap.add_argument("--wrong-share", type=float, default=0.1, help="wrong loops per true loop")
    ap.add_argument("--methods", default="gnc,cauchy,none")
    ap.add_argument("--loop-seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    drive = simulated_drive(args.seed, args.length, keyframe_m=args.keyframe_m)
    rng = np.random.default_rng(args.loop_seed)
    true = true_loops(drive, true_loop_pairs(drive, every=args.every), rng)
    wrong = wrong_loops(drive, round(args.wrong_share * len(true)), rng)
    print(
        f"drive seed {args.seed}: {drive.travelled_m[-1]:.0f} m, {len(drive.odom)} keyframes, odometry drift "
        f"{100 * drive.drift():.2f} % (max position error per metre after 100 m); {len(true)} true loops, "
        f"{len(wrong)} wrong ({time.perf_counter() - t0:.1f} s to build)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name, loops in (("true loops", true), (f"+ {len(wrong)} wrong", true + wrong)):
            folder = write_results_folder(Path(tmp) / f"{len(loops)}.sgpr", drive, loops)
            for method in args.methods.split(","):
                r = optimize_results(folder, OptimizeOptions(method=method))
                kept = r.loops["kept"].to_numpy(bool)
                wrong_rej = (~kept[len(true) :]).mean() if len(loops) > len(true) else float("nan")
                true_rej = (~kept[: len(true)]).mean()
                print(
                    f"  {name:12s} {method:6s} ATE {r.ate_before_m:7.3f} -> {r.ate_after_m:7.3f} m "
                    f"({r.ate_before_m / r.ate_after_m:6.1f}x)  wrong rejected {wrong_rej:5.1%}  "
                    f"true rejected {true_rej:5.1%}  {r.seconds:6.1f} s"
                )


if __name__ == "__main__":
    main()
