"""Fuzz `sgpr-logs info` and `detect` with damaged MCAP, ROS 1 and ROS 2 logs.

Seeds: tiny simulated drives (MCAP, ROS 1 bag with lz4 chunks and rewritten without compression), a
cut-down copy of sample_logs/town.mcap, and the real bags of ../shared/data/bags where present
(copied first). Each case copies one seed, mutates it (benchmarks/fuzz_mutations.py: bit flips,
byte runs, truncation, record lengths / counts / fields, records swapped / duplicated / deleted,
topic and type names, PointCloud2 layouts, db3 rows, metadata.yaml) and runs the commands in a
subprocess with a time limit. Classes: clean (exit 0), clean_error (exit 2, one `error:` line, no
traceback), traceback, hang, signal, modified (input changed or files made beside it), other_exit.
Failing cases are copied to --out with the command that reproduces them. Same --seed, same cases.

    python benchmarks/fuzz_logs.py --cases 300 --seed 1 --jobs 2
    python benchmarks/fuzz_logs.py --seed 1 --replay 17        # run case 17 again, show its output
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fuzz_mutations as fm
import fuzz_mutations_ros as fr

REPO = Path(__file__).resolve().parents[1]
SHARED_BAGS = REPO.parent / "shared" / "data" / "bags"
DEFAULT_SEED = 1
CLASSES = ("clean", "clean_error", "traceback", "hang", "signal", "modified", "other_exit")
FAILING = ("traceback", "hang", "signal", "modified", "other_exit")
SIM_ARGS = ("--beams", "8", "--columns", "128", "--rate", "2", "--length", "200")


Mutator = Callable[[random.Random, Path, str], str]
ALL_KINDS = ("mcap", "ros1", "ros2-db3", "ros2-mcap")
MCAP_KINDS = ("mcap", "ros2-mcap")
MUTATORS: dict[str, tuple[Mutator, tuple[str, ...], float]] = {
    # name: (function, container kinds it applies to, weight)
    "bitflip": (fm.bitflip, ALL_KINDS, 2.0),
    "byte_run": (fm.byte_run, ALL_KINDS, 1.5),
    "truncate": (fm.truncate, ALL_KINDS, 1.0),
    "mcap_record_length": (fm.mcap_record_length, MCAP_KINDS, 1.5),
    "mcap_chunk_field": (fm.mcap_chunk_field, MCAP_KINDS, 1.0),
    "mcap_records": (fm.mcap_records_shuffle, MCAP_KINDS, 1.5),
    "mcap_rewrite": (fm.mcap_rewrite, MCAP_KINDS, 2.5),
    "ros1_field": (fr.ros1_field, ("ros1",), 2.5),
    "ros1_records": (fr.ros1_records_shuffle, ("ros1",), 1.0),
    "ros1_rewrite": (fr.ros1_rewrite, ("ros1",), 2.5),
    "db3_rows": (fr.db3_rows, ("ros2-db3",), 3.0),
    "metadata_yaml": (fr.metadata_yaml, ("ros2-db3", "ros2-mcap"), 1.0),
}


def pick_mutator(rng: random.Random, kind: str) -> str:
    names = [n for n, (_, kinds, _) in MUTATORS.items() if kind in kinds]
    return rng.choices(names, weights=[MUTATORS[n][2] for n in names])[0]


@dataclass(frozen=True)
class SeedLog:
    name: str
    kind: str  # mcap, ros1, ros2-db3, ros2-mcap
    path: Path
    weight: float


@dataclass
class CaseResult:
    index: int
    seed_log: str
    mutation: str
    description: str
    klass: str = "clean"
    runs: list[dict] = field(default_factory=list)
    seconds: float = 0.0


# ---------------------------------------------------------------- seeds


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sgpr_logs", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[var] = "1"
    return env


def _cut_mcap(src: Path, dst: Path, clouds: int) -> None:
    """The first `clouds` clouds of an MCAP and every other message up to them, rewritten."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fh, dst.open("wb") as out:
        w = Writer(out)
        w.start(profile="ros2", library="fuzz seed")
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        seen = 0
        for schema, channel, message in make_reader(fh).iter_messages():
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in cids:
                cids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, sids[schema.id], channel.metadata
                )
            if schema.name.endswith("PointCloud2"):
                seen += 1
                if seen > clouds:
                    break
            w.add_message(cids[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()


def _foxglove_mcap(src: Path, dst: Path, clouds: int) -> None:
    """The first clouds of a simulated MCAP as JSON foxglove.PointCloud, other messages kept (CDR)."""
    import base64

    from mcap.reader import make_reader
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    from sgpr_logs.reader.foxglove_pointcloud import NUMERIC_TO_POINTFIELD

    to_numeric = {v: k for k, v in NUMERIC_TO_POINTFIELD.items()}
    store = get_typestore(Stores.ROS2_HUMBLE)
    schema = {"title": "foxglove.PointCloud", "type": "object"}
    with src.open("rb") as fh, dst.open("wb") as out:
        w = Writer(out)
        w.start(profile="", library="fuzz seed")
        fox = w.register_schema("foxglove.PointCloud", "jsonschema", json.dumps(schema).encode())
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        seen = 0
        for sch, channel, message in make_reader(fh).iter_messages():
            data = message.data
            if sch.name.endswith("PointCloud2"):
                seen += 1
                if seen > clouds:
                    break
                msg = store.deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
                fields = [
                    {"name": f.name, "offset": f.offset, "type": to_numeric[f.datatype]} for f in msg.fields
                ]
                stamp = {"sec": msg.header.stamp.sec, "nsec": msg.header.stamp.nanosec}
                pose = {
                    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                }
                obj = {
                    "timestamp": stamp,
                    "frame_id": msg.header.frame_id,
                    "pose": pose,
                    "point_stride": msg.point_step,
                    "fields": fields,
                    "data": base64.b64encode(msg.data.tobytes()).decode(),
                }
                data = json.dumps(obj).encode()
                if channel.id not in cids:
                    cids[channel.id] = w.register_channel(channel.topic, "json", fox)
            elif channel.id not in cids:
                if sch.id not in sids:
                    sids[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                cids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sids[sch.id])
            w.add_message(cids[channel.id], message.log_time, data, message.publish_time)
        w.finish()


def _plain_bag(src: Path, dst: Path) -> None:
    """The same ROS 1 bag with uncompressed chunks, so that records inside chunks can be hit."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(src) as reader, Writer(dst) as w:
        conns = {
            c.id: w.add_connection(
                c.topic,
                c.msgtype,
                msgdef=c.msgdef.data,
                md5sum=c.digest,
                callerid=c.ext.callerid,
                latching=c.ext.latching,
            )
            for c in reader.connections
        }
        for c, t, data in reader.messages():
            w.write(conns[c.id], t, data)


def prepare_seeds(work: Path, use_real: bool = True) -> list[SeedLog]:
    """Build (once per work folder) and list the seed logs; all deterministic."""
    seeds = work / "seeds"
    seeds.mkdir(parents=True, exist_ok=True)
    out: list[SeedLog] = []
    for name, seed in (("sim.mcap", "3"), ("sim.bag", "5")):
        if not (seeds / name).exists():
            subprocess.run(
                _cli("simulate", "-o", str(seeds / name), "--seed", seed, *SIM_ARGS),
                env=_env(),
                check=True,
                capture_output=True,
            )
    if not (seeds / "sim_plain.bag").exists():
        _plain_bag(seeds / "sim.bag", seeds / "sim_plain.bag")
    if not (seeds / "town_cut.mcap").exists():
        _cut_mcap(REPO / "sample_logs" / "town.mcap", seeds / "town_cut.mcap", clouds=6)
    if not (seeds / "foxglove.mcap").exists():
        _foxglove_mcap(seeds / "sim.mcap", seeds / "foxglove.mcap", clouds=20)
    out += [
        SeedLog("sim.mcap", "mcap", seeds / "sim.mcap", 3.0),
        SeedLog("foxglove.mcap", "mcap", seeds / "foxglove.mcap", 1.0),
        SeedLog("sim.bag", "ros1", seeds / "sim.bag", 1.5),
        SeedLog("sim_plain.bag", "ros1", seeds / "sim_plain.bag", 2.0),
        SeedLog("town_cut.mcap", "mcap", seeds / "town_cut.mcap", 1.0),
    ]
    real = (
        ("embag/test.bag", "ros1", 1.0),
        ("ros_numpy/test.bag", "ros1", 1.0),
        ("evo/tf_example.bag", "ros1", 0.5),
        ("evo/nav2_turtlebot.mcap", "mcap", 0.5),
        ("embag/test_ros2_sqlite3", "ros2-db3", 1.5),
        ("embag/test_ros2_mcap_zstd", "ros2-mcap", 1.0),
        ("evo/tf_example", "ros2-db3", 0.5),
    )
    if use_real and SHARED_BAGS.is_dir():
        for rel, kind, weight in real:
            src = SHARED_BAGS / rel
            dst = seeds / "real" / rel
            if not dst.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)
                for p in [dst, *dst.rglob("*")] if dst.is_dir() else [dst]:
                    p.chmod(0o755 if p.is_dir() else 0o644)
            out.append(SeedLog("real/" + rel, kind, dst, weight))
    return out


# ---------------------------------------------------------------- one case


def tree_state(folder: Path) -> tuple[str, tuple[str, ...]]:
    """Hash of every file under `folder` (names and bytes) and the list of names."""
    h = hashlib.sha256()
    names = []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        names.append(rel)
        h.update(rel.encode() + b"\0")
        if p.is_file() and not p.is_symlink():
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest(), tuple(names)


def classify(rc: int | None, out: str, err: str) -> str:
    if rc is None:
        return "hang"
    if "Traceback" in out or "Traceback" in err or rc == 1:
        return "traceback"
    if rc < 0:
        return "signal"
    if rc == 0:
        return "clean"
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    return "clean_error" if rc == 2 and len(errors) == 1 else "other_exit"


def _run(cmd: list[str], timeout: float) -> tuple[int | None, str, str, float]:
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=_env(),
        text=True,
        errors="replace",
        start_new_session=True,
        stdin=subprocess.DEVNULL,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
        rc: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        rc = None
    return rc, out, err, time.perf_counter() - t0


def make_case(
    seeds: list[SeedLog],
    seed: int,
    index: int,
    commands: tuple[str, ...],
    detect_share: float,
    case_dir: Path,
) -> tuple[CaseResult, Path, tuple[str, ...]]:
    """Copy a seed log into case_dir/in and mutate it; deterministic in (seed, index)."""
    rng = random.Random(f"sgpr-fuzz/{seed}/{index}")
    log = rng.choices(seeds, weights=[s.weight for s in seeds])[0]
    draw = rng.random()  # drawn always: the same case whatever --commands says
    run_detect = "detect" in commands and ("info" not in commands or draw < detect_share)
    cmds = tuple(c for c in commands if c != "detect" or run_detect)
    mutation = pick_mutator(rng, log.kind)
    target = case_dir / "in" / log.path.name
    target.parent.mkdir(parents=True)
    (shutil.copytree if log.path.is_dir() else shutil.copyfile)(log.path, target)
    try:
        desc = MUTATORS[mutation][0](rng, target, log.kind)
    except Exception as exc:  # a mutator that cannot parse this seed: fall back to bit flips
        desc = f"({mutation} failed: {type(exc).__name__}: {exc}) " + MUTATORS["bitflip"][0](
            rng, target, log.kind
        )
    for stray in target.parent.rglob("*.tmp"):
        stray.unlink()
    return CaseResult(index, log.name, mutation, desc), target, cmds


def run_case(
    seeds: list[SeedLog],
    seed: int,
    index: int,
    commands: tuple[str, ...],
    detect_share: float,
    timeout: float,
    work: Path,
    keep_dir: Path | None,
    replay: str = "",
) -> CaseResult:
    t0 = time.perf_counter()
    case_dir = work / f"case-{index}"
    shutil.rmtree(case_dir, ignore_errors=True)
    result, target, cmds = make_case(seeds, seed, index, commands, detect_share, case_dir)
    keep = case_dir / "kept"
    shutil.copytree(case_dir / "in", keep)
    before = tree_state(case_dir / "in")
    worst = "clean"
    for cmd in cmds:
        args = (
            ["info", str(target)]
            if cmd == "info"
            else ["detect", str(target), "-o", str(case_dir / "out"), "--workers", "1", "-q"]
        )
        rc, out, err, dt = _run(_cli(*args), timeout)
        klass = classify(rc, out, err)
        after = tree_state(case_dir / "in")
        if after != before and klass != "hang":
            klass = "modified"
        result.runs.append(
            {
                "command": cmd,
                "rc": rc,
                "class": klass,
                "seconds": round(dt, 2),
                "stderr_tail": err.strip().splitlines()[-6:],
                "stdout_tail": out.strip().splitlines()[-3:],
            }
        )
        if CLASSES.index(klass) > CLASSES.index(worst):
            worst = klass
    result.klass = worst
    result.seconds = time.perf_counter() - t0
    if worst in FAILING and keep_dir is not None:
        dst = keep_dir / f"case-{index}"
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(keep, dst / "in")
        info = {
            **result.__dict__,
            "seed": seed,
            "replay": f"python benchmarks/fuzz_logs.py --seed {seed} --replay {index}{replay}",
            "command": f"sgpr-logs {result.runs[-1]['command']} {dst / 'in' / target.name}",
        }
        (dst / "case.json").write_text(json.dumps(info, indent=1, default=str) + "\n")
    shutil.rmtree(case_dir, ignore_errors=True)
    return result


# ---------------------------------------------------------------- many cases


def run_fuzz(
    cases: int,
    seed: int = DEFAULT_SEED,
    timeout: float = 60.0,
    jobs: int = 2,
    commands: tuple[str, ...] = ("info", "detect"),
    detect_share: float = 0.25,
    out_dir: Path | None = None,
    work: Path | None = None,
    first: int = 0,
    use_real: bool = True,
    only: tuple[str, ...] = (),
) -> list[CaseResult]:
    """Run cases first..first+cases-1; failing ones are copied to out_dir (when given)."""
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="sgpr-fuzz-")) if own else work
    try:
        seeds = [s for s in prepare_seeds(work, use_real) if not only or s.name in only]
        replay = f" --commands {','.join(commands)} --detect-share {detect_share}"
        replay += f" --only {','.join(only)}" if only else ""
        replay += "" if use_real else " --no-real"
        if not seeds:
            raise SystemExit(f"no seed log named {', '.join(only)}")
        cases_dir = work / "cases"
        cases_dir.mkdir(exist_ok=True)
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            futures = [
                pool.submit(
                    run_case, seeds, seed, i, commands, detect_share, timeout, cases_dir, out_dir, replay
                )
                for i in range(first, first + cases)
            ]
            return [f.result() for f in futures]
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def report(results: list[CaseResult], seconds: float) -> str:
    counts = Counter(r.klass for r in results)
    runs = Counter(run["command"] for r in results for run in r.runs)
    lines = [
        f"{len(results)} cases ({', '.join(f'{n} {c}' for c, n in sorted(runs.items()))} runs) in "
        f"{seconds:.1f} s ({seconds / max(1, len(results)):.2f} s/case wall)"
    ]
    lines.append("  ".join(f"{c} {counts.get(c, 0)}" for c in CLASSES))
    head = f"{'mutation':20s} {'cases':>5s} " + " ".join(f"{c[:11]:>11s}" for c in CLASSES)
    lines.append(head)
    for name in MUTATORS:
        rs = [r for r in results if r.mutation == name]
        if rs:
            c = Counter(r.klass for r in rs)
            lines.append(f"{name:20s} {len(rs):5d} " + " ".join(f"{c.get(k, 0):11d}" for k in CLASSES))
    seeds = Counter(r.seed_log for r in results)
    lines.append("seed logs: " + ", ".join(f"{s} {n}" for s, n in sorted(seeds.items())))
    for r in results:
        if r.klass in FAILING:
            bad = next(run for run in r.runs if run["class"] == r.klass)
            tail = " | ".join(bad["stderr_tail"][-2:])
            lines.append(
                f"FAIL case {r.index} {r.klass} [{bad['command']}] {r.seed_log}: {r.description} :: {tail}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per command run")
    ap.add_argument("--jobs", type=int, default=2, help="cases run in parallel")
    ap.add_argument("--commands", default="info,detect")
    ap.add_argument("--detect-share", type=float, default=0.25, help="share of cases that also run detect")
    ap.add_argument("--out", type=Path, default=Path("fuzz-failures"), help="folder for failing cases")
    ap.add_argument("--work", type=Path, default=None, help="folder for seeds and cases (default: temporary)")
    ap.add_argument("--replay", type=int, default=None, help="run this one case and print its output")
    ap.add_argument("--no-real", action="store_true", help="simulated and sample seeds only")
    ap.add_argument("--only", default="", help="comma-separated seed logs to use (names as in the report)")
    ap.add_argument("--results", type=Path, default=None, help="write every case as a JSON line here")
    args = ap.parse_args(argv)
    commands = tuple(c for c in args.commands.split(",") if c)
    if not commands or set(commands) - {"info", "detect"}:
        ap.error("--commands: info, detect or info,detect")
    t0 = time.perf_counter()
    first, cases = (args.replay, 1) if args.replay is not None else (0, args.cases)
    results = run_fuzz(
        cases,
        args.seed,
        args.timeout,
        args.jobs,
        commands,
        args.detect_share,
        args.out,
        args.work,
        first,
        not args.no_real,
        tuple(n for n in args.only.split(",") if n),
    )
    if args.replay is not None:
        print(json.dumps(results[0].__dict__, indent=1, default=str))
    if args.results is not None:
        args.results.write_text("".join(json.dumps(r.__dict__, default=str) + "\n" for r in results))
    print(report(results, time.perf_counter() - t0))
    return 1 if any(r.klass in FAILING for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
