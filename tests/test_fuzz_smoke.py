"""A short run of benchmarks/fuzz_logs.py: damaged logs give clean errors, never a crash or a hang."""

from __future__ import annotations

import importlib.util
import random
import struct
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
SMOKE_SEED = 20261217  # not the benchmark's default seed, so the two runs cover different cases


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


fuzz = _load("fuzz_logs")
mutations = sys.modules["fuzz_mutations"]


def test_classes_of_outcomes():
    assert fuzz.classify(0, "ok", "WARNING x: y") == "clean"
    assert fuzz.classify(2, "", "WARNING a: b\nerror: log.mcap: damaged") == "clean_error"
    assert fuzz.classify(2, "", "Traceback (most recent call last):\nerror: x") == "traceback"
    assert fuzz.classify(1, "", "boom") == "traceback"
    assert fuzz.classify(2, "", "Usage: sgpr-logs ...") == "other_exit"
    assert fuzz.classify(-11, "", "") == "signal"
    assert fuzz.classify(None, "", "") == "hang"


def test_runner_sees_signals_and_hangs():
    rc, _, _, _ = fuzz._run(
        [sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"], 20
    )
    assert fuzz.classify(rc, "", "") == "signal"
    rc, _, _, dt = fuzz._run([sys.executable, "-c", "import time; time.sleep(30)"], 1)
    assert rc is None and dt < 10


def test_cases_are_deterministic(tmp_path):
    seeds = [fuzz.SeedLog("town.mcap", "mcap", tmp_path / "seed.mcap", 1.0)]
    blob = bytes(random.Random(0).getrandbits(8) for _ in range(4096))
    seeds[0].path.write_bytes(mutations.MCAP_MAGIC + blob)
    a = fuzz.make_case(seeds, 5, 3, ("info",), 0.0, tmp_path / "a")
    b = fuzz.make_case(seeds, 5, 3, ("info",), 0.0, tmp_path / "b")
    assert a[0].description == b[0].description
    assert a[1].read_bytes() == b[1].read_bytes() != seeds[0].path.read_bytes()


def test_pc2_slots_find_the_layout_of_a_ros2_cloud():
    name = b"x\x00"
    msg = bytearray(b"\x00\x01\x00\x00" + struct.pack("<iI", 1, 2) + struct.pack("<I", 6) + b"lidar\x00")
    msg += b"\x00\x00"  # align to 4
    msg += struct.pack("<III", 1, 3, 1) + struct.pack("<I", len(name)) + name + b"\x00\x00"
    msg += struct.pack("<I", 0) + b"\x07" + b"\x00\x00\x00" + struct.pack("<I", 1)
    msg += b"\x00" + b"\x00\x00\x00" + struct.pack("<III", 4, 12, 12) + bytes(12) + b"\x01"
    slots = mutations.pc2_slots(bytes(msg), ros1=False)
    assert struct.unpack_from("<I", msg, slots["width"][0])[0] == 3
    assert msg[slots["field0.datatype"][0]] == 7
    assert struct.unpack_from("<I", msg, slots["point_step"][0])[0] == 4
    assert struct.unpack_from("<I", msg, slots["data_length"][0])[0] == 12


def test_fuzz_smoke(tmp_path):
    """50 cases, a few of them through detect: no traceback, hang or signal, the input untouched."""
    results = fuzz.run_fuzz(
        50,
        seed=SMOKE_SEED,
        timeout=120,
        jobs=2,
        detect_share=0.08,
        out_dir=tmp_path / "failures",
        work=tmp_path / "work",
    )
    counts = {c: sum(r.klass == c for r in results) for c in fuzz.CLASSES}
    failing = [
        f"case {r.index} {r.klass}: {r.description} {r.runs}" for r in results if r.klass in fuzz.FAILING
    ]
    assert len(results) == 50
    assert not failing, "\n".join(failing)
    assert counts["clean"] + counts["clean_error"] == 50
    assert any(run["command"] == "detect" for r in results for run in r.runs)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
