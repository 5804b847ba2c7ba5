"""End-to-end `detect` on a simulated 10 Hz 64-beam drive: time per stage, multiple of real time,
and peak memory for two drive lengths (each in its own process, so ru_maxrss is that run's own).

    python benchmarks/bench_detect.py                 # 10-minute drive, lengths 5 and 10 minutes
    python benchmarks/bench_detect.py --minutes 20 --lengths 600,1200
    python benchmarks/bench_detect.py --log some.mcap --registration both   # any log, as it is

Each length runs with registration (`verification.registration`) off and on (`--registration
both`, the default) and prints the verification time (the geometry stage: node check, and with
registration the GICP of the node-checked candidates) per candidate row, with the ratio.

The drive is simulated once and cached in scratch/ (the shorter length is its first part, copied
record by record), so reruns only time the detection. Each run is preceded by one plain read of
the log, whose time is printed: the detection then reads it from the page cache.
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
                  "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "children_maxrss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0}))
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


def _tree_pss_mb(pid: int) -> float | None:
    """Proportional set size of a process and all its descendants (Linux): shared pages counted
    once across them, so forked workers are not counted twice. None where /proc cannot say."""
    total_kb, todo, seen = 0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total_kb += int(line.split()[1])
                    break
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            if p == pid:
                return None
    return total_kb / 1024.0


def read_seconds(path: Path) -> float:
    """Seconds to read the file's bytes once (this also leaves it in the page cache, so the
    detection that follows reads it from memory as on a machine with room for it)."""
    t0 = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        buf = bytearray(16 << 20)
        while f.readinto(buf):
            pass
    return time.perf_counter() - t0


def run_child(log: Path, out: Path, opts: dict) -> dict:
    """One detect run in a fresh process; `process_s` is its whole life, imports included, and
    `peak_pss_mb` the largest memory of it and its workers together, sampled every 0.2 s."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(log), str(out), json.dumps(opts)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    peak = None
    while proc.poll() is None:
        now = _tree_pss_mb(proc.pid)
        if now is not None:
            peak = now if peak is None else max(peak, now)
        time.sleep(0.2)
    stdout, stderr = proc.communicate()
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"detect failed on {log}:\n{stderr[-3000:]}")
    return {**json.loads(stdout.strip().splitlines()[-1]), "process_s": process_s, "peak_pss_mb": peak}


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
    ap.add_argument("--workers", type=int, default=None, help="graph worker processes (default: detect's)")
    ap.add_argument("--registration", choices=["off", "on", "both"], default="both")
    ap.add_argument("--log", type=Path, default=None, help="time this log instead of the simulated drive")
    args = ap.parse_args()
    if args.log is not None:
        return run_lengths(args, args.log, [log_span_s(args.log)[1]])
    full = SCRATCH / f"drive_seed{SEED}_{args.minutes:g}min.mcap"
    if not full.is_file():
        simulate(full, args.minutes)
    _, span = log_span_s(full)
    print(f"drive: {full.relative_to(REPO)} ({span:.1f} s, {full.stat().st_size / 1e9:.2f} GB)")
    if args.simulate_only:
        return
    lengths = [float(v) for v in args.lengths.split(",")] if args.lengths else [span / 2, span]
    run_lengths(args, full, lengths)


def run_lengths(args: argparse.Namespace, full: Path, lengths: list[float]) -> None:
    _, span = log_span_s(full)
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.registration]
    opts: dict = {"weights": args.weights or default_weights()}
    if args.keyframe_distance:
        opts["keyframes.distance_m"] = args.keyframe_distance
    if args.workers is not None:
        opts["workers"] = args.workers
    print(f"options: {opts}")
    rows = []
    for seconds, registration in [(sec, on) for sec in lengths for on in modes]:
        log = full if seconds >= span else SCRATCH / f"{full.stem}_first{seconds:.0f}s.mcap"
        if not log.is_file():
            truncate(full, log, seconds)
        raw = read_seconds(log)
        tag = "_registration" if registration else ""
        r = run_child(log, SCRATCH / f"out_{log.stem}{tag}", {**opts, "registration": registration})
        s = r["summary"]
        rows.append((seconds, s, r, registration))
        print(
            f"\n{log.name}, registration {'on' if registration else 'off'}: "
            f"{s['keyframes']} keyframes, {s['candidates']} candidates, "
            f"{s['accepted']} accepted"
            + (f", F1-max {s['f1_max']:.3f}" if s.get("f1_max") is not None else "")
        )
        print(f"  raw read   {raw:8.2f} s ({log.stat().st_size / raw / 1e9:.1f} GB/s, just before the run)")
        for stage, sec in s["seconds"].items():
            print(f"  {stage:<10} {sec:8.2f} s")
        dur = s["log_duration_s"]
        print(f"  {'detect':<10} {r['wall_s']:8.2f} s (run_detection)")
        print(
            f"  {'process':<10} {r['process_s']:8.2f} s for {dur:.1f} s of drive, interpreter and imports "
            f"included: {dur / r['process_s']:.1f}x faster than real time"
        )
        pss = r["peak_pss_mb"]
        print(
            f"  memory     {pss if pss is not None else float('nan'):8.0f} MB peak PSS of the run and its "
            f"workers together; peak RSS {r['ru_maxrss_mb']:.0f} MB main process, "
            f"{r['children_maxrss_mb']:.0f} MB the largest worker (shared pages counted in both)"
        )
    print(
        "\nlength_s  reg  keyframes  candidates  process_s  x_real_time  verify_ms_per_candidate  "
        "peak_pss_mb  main_rss_mb  worker_rss_mb"
    )
    per_candidate: dict[float, dict[bool, float]] = {}
    for seconds, s, r, registration in rows:
        pss = r["peak_pss_mb"] if r["peak_pss_mb"] is not None else float("nan")
        verify_ms = 1e3 * s["seconds"]["geometry"] / max(s["candidates"], 1)
        per_candidate.setdefault(seconds, {})[registration] = verify_ms
        print(
            f"{s['log_duration_s']:8.1f}  {'on ' if registration else 'off'}  {s['keyframes']:9d}  "
            f"{s['candidates']:10d}  {r['process_s']:9.1f}  {s['log_duration_s'] / r['process_s']:11.1f}  "
            f"{verify_ms:23.2f}  {pss:11.0f}  {r['ru_maxrss_mb']:11.0f}  {r['children_maxrss_mb']:13.0f}"
        )
    for seconds, ms in per_candidate.items():
        if len(ms) == 2:
            print(
                f"length {seconds:.0f} s: verification {ms[True]:.2f} ms per candidate with registration, "
                f"{ms[False]:.2f} without: {ms[True] / max(ms[False], 1e-9):.2f}x"
            )


if __name__ == "__main__":
    main()
