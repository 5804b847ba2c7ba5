"""End-to-end `detect` on a simulated 10 Hz 64-beam drive: time per stage, multiple of real time,
and peak memory for two drive lengths (each in its own process, so ru_maxrss is that run's own).

    python benchmarks/bench_detect.py                 # 10-minute drive, lengths 5 and 10 minutes
    python benchmarks/bench_detect.py --minutes 20 --lengths 600,1200

The drive is simulated once and cached in scratch/ (the shorter length is its first part, copied
record by record), so reruns only time the detection.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRATCH = REPO / "scratch" / "bench_detect"
SEED = 4242  # not a training seed (see the model section) nor an evaluation seed (3000-3999)
CRUISE_MPS = 9.0

CHILD = r"""
import json, resource, sys, time
from sgpr_logs.pipeline import run_detection
opts = json.loads(sys.argv[3])
t0 = time.perf_counter()
res = run_detection(sys.argv[1], output_dir=sys.argv[2], **opts)
wall = time.perf_counter() - t0
print(json.dumps({"summary": res.summary, "wall_s": wall,
                  "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def simulate(path: Path, minutes: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    length = minutes * 60.0 * CRUISE_MPS
    cmd = [
        sys.executable,
        "-m",
        "sgpr_logs",
        "simulate",
        "-o",
        str(path),
        "--seed",
        str(SEED),
        "--length",
        f"{length:.0f}",
        "--rate",
        "10",
        "--beams",
        "64",
    ]
    print("simulating:", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    tmp = path.with_suffix(".partial.mcap")
    cmd[cmd.index("-o") + 1] = str(tmp)
    subprocess.run(cmd, check=True)
    tmp.rename(path)
    print(f"simulated in {time.perf_counter() - t0:.0f} s", flush=True)


def log_span_s(path: Path) -> tuple[int, float]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    return stats.message_start_time, (stats.message_end_time - stats.message_start_time) * 1e-9


def truncate(src: Path, dst: Path, seconds: float) -> None:
    """The first `seconds` of a log, every record copied unchanged (static TF included)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    start, _ = log_span_s(src)
    end = start + int(seconds * 1e9)
    tmp = dst.with_suffix(".partial.mcap")
    with open(src, "rb") as fi, open(tmp, "wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="bench_detect")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(ending_before=end):
            if channel.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], dict(channel.metadata)
                )
            w.add_message(
                channels[channel.id],
                log_time=msg.log_time,
                data=msg.data,
                publish_time=msg.publish_time,
                sequence=msg.sequence,
            )
        w.finish()
    tmp.rename(dst)


def run_child(log: Path, out: Path, opts: dict) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(log), str(out), json.dumps(opts)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        sys.exit(f"detect failed on {log}:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def default_weights() -> str | None:
    """The shipped model when it exists, else the authors' weights beside the repository."""
    from sgpr_logs.errors import SgprError
    from sgpr_logs.model.weights import load_weights

    try:
        load_weights(None)
        return None
    except SgprError:
        authors = REPO.parent / "shared" / "data" / "sgpr_reference" / "model.pth"
        return str(authors) if authors.is_file() else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the simulated drive")
    ap.add_argument(
        "--lengths",
        default=None,
        help="seconds of drive to run, comma separated (default: half and all of the drive)",
    )
    ap.add_argument("--simulate-only", action="store_true")
    ap.add_argument("--weights", default=None, help="model weights (default: shipped, else the authors')")
    ap.add_argument("--keyframe-distance", type=float, default=None, help="keyframe spacing (default 1 m)")
    args = ap.parse_args()
    full = SCRATCH / f"drive_seed{SEED}_{args.minutes:g}min.mcap"
    if not full.is_file():
        simulate(full, args.minutes)
    _, span = log_span_s(full)
    print(f"drive: {full.relative_to(REPO)} ({span:.1f} s, {full.stat().st_size / 1e9:.2f} GB)")
    if args.simulate_only:
        return
    lengths = [float(v) for v in args.lengths.split(",")] if args.lengths else [span / 2, span]
    opts: dict = {"weights": args.weights or default_weights()}
    if args.keyframe_distance:
        opts["keyframe_distance_m"] = args.keyframe_distance
    print(f"options: {opts}")
    rows = []
    for seconds in lengths:
        log = full if seconds >= span else SCRATCH / f"{full.stem}_first{seconds:.0f}s.mcap"
        if not log.is_file():
            truncate(full, log, seconds)
        r = run_child(log, SCRATCH / f"out_{log.stem}", opts)
        s = r["summary"]
        rows.append((seconds, s, r))
        print(
            f"\n{log.name}: {s['keyframes']} keyframes, {s['candidates']} candidates, "
            f"{s['accepted']} accepted"
            + (f", F1-max {s['f1_max']:.3f}" if s.get("f1_max") is not None else "")
        )
        for stage, sec in s["seconds"].items():
            print(f"  {stage:<10} {sec:8.2f} s")
        dur = s["log_duration_s"]
        print(
            f"  {'total':<10} {r['wall_s']:8.2f} s for {dur:.1f} s of drive: "
            f"{dur / r['wall_s']:.1f}x faster than real time"
        )
        print(f"  peak RSS   {r['ru_maxrss_mb']:8.0f} MB")
    print("\nlength_s  keyframes  wall_s  x_real_time  peak_rss_mb")
    for _seconds, s, r in rows:
        print(
            f"{s['log_duration_s']:8.1f}  {s['keyframes']:9d}  {r['wall_s']:6.1f}  "
            f"{s['log_duration_s'] / r['wall_s']:11.1f}  {r['ru_maxrss_mb']:11.0f}"
        )


if __name__ == "__main__":
    main()
