"""How fast the reader decodes LiDAR clouds, beside merely reading (and decompressing) the file.

Makes a 64-beam log itself (1875 columns = 120,000 points a scan, point_step 32 with x, y, z,
intensity, time, label, ring and padding; about 3 % no-return NaN rows) in a temporary folder as
MCAP uncompressed, MCAP zstd (4 MB chunks) and a ROS 1 bag, then for each prints:
  raw      seconds to read the file's bytes (8 MB reads, page cache warm); the reader itself
           memory-maps MCAP chunks and uncompressed ROS 1 bag chunks, so it never makes this copy
  +decomp  MCAP zstd: seconds to read every record and decompress every chunk with the same
           zstandard library the reader uses (one thread, nothing parsed); others: = raw
  decode   seconds (wall) for `open_log(path).scans()` to yield every Scan (finite xyz float32 +
           uint32 labels; numba's one-pass kernel where numba is installed), including opening
           the log; chunks are read and decompressed by a read-ahead thread while the caller
           decodes, so on a free second core decode can overlap
  cpu      CPU seconds of that decode, all threads (on a loaded machine wall time approaches this)
  ratio    decode / +decomp (the floor: raw + decompression); the target is < 1.5
Each figure is the best of 5 interleaved runs; a first untimed decode warms the page cache and the
per-process type-store cache. The machine may be shared: compare ratios within one run.

    python benchmarks/bench_read.py [--scans 150] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

BEAMS, COLUMNS = 64, 1875
T0 = 1_700_000_000_000_000_000


def synthetic_scan(i: int, rng: np.random.Generator) -> np.ndarray:
    """One organised 64 x 1875 scan of a street: ground, walls at 8-30 m, ~3 % no-return rows."""
    el = np.deg2rad(np.linspace(-24.9, 2.0, BEAMS))[:, None]
    az = np.linspace(-np.pi, np.pi, COLUMNS, endpoint=False)[None, :] + 0.01 * i
    ground = np.where(el < 0, 1.8 / np.maximum(-np.sin(el), 1e-3), np.inf)
    wall = 8.0 + 22.0 * (0.5 + 0.5 * np.sin(3 * az + 0.1 * i)) ** 2 / np.maximum(np.cos(el), 0.2)
    r = np.minimum(ground, wall) + rng.normal(0, 0.02, (BEAMS, COLUMNS))
    x = r * np.cos(el) * np.cos(az)
    y = r * np.cos(el) * np.sin(az)
    z = r * np.sin(el)
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "t", "label", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
            "offsets": [0, 4, 8, 12, 16, 20, 24],
            "itemsize": 32,
        }
    )
    pts = np.zeros((BEAMS, COLUMNS), dtype=dtype)
    pts["x"], pts["y"], pts["z"] = x, y, z
    pts["intensity"] = rng.random((BEAMS, COLUMNS))
    pts["t"] = np.linspace(0, 0.1, COLUMNS)[None, :]
    pts["label"] = np.where(ground < wall, 40, 50) | (np.arange(COLUMNS)[None, :] // 200 << 16)
    pts["ring"] = np.arange(BEAMS)[:, None]
    miss = rng.random((BEAMS, COLUMNS)) < 0.03
    pts["x"][miss] = np.nan
    return pts.reshape(-1)


def _cloud(types, pts: np.ndarray, stamp_ns: int, ros1: bool):
    fields = [
        types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
        for n, o, d in [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
            ("intensity", 12, 7),
            ("t", 16, 7),
            ("label", 20, 6),
            ("ring", 24, 4),
        ]
    ]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    hkw = {"seq": 0} if ros1 else {}
    header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="lidar", **hkw)
    return types["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=BEAMS,
        width=COLUMNS,
        fields=fields,
        is_bigendian=False,
        point_step=32,
        row_step=32 * COLUMNS,
        data=pts.view(np.uint8),
        is_dense=False,
    )


def make_logs(folder: Path, scans: int) -> dict[str, Path]:
    from mcap.writer import CompressionType, Writer
    from rosbags.rosbag1 import Writer as BagWriter
    from rosbags.typesys import Stores, get_typestore

    ts2, ts1 = get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)
    pc2 = "sensor_msgs/msg/PointCloud2"
    rng = np.random.default_rng(0)
    clouds = [synthetic_scan(i, rng) for i in range(min(scans, 10))]  # reuse: generation is not measured
    paths = {
        "mcap": folder / "drive.mcap",
        "mcap-zstd": folder / "drive_zstd.mcap",
        "ros1-bag": folder / "drive.bag",
    }
    for p in paths.values():
        p.unlink(missing_ok=True)
    for name in ("mcap", "mcap-zstd"):
        comp = CompressionType.ZSTD if name == "mcap-zstd" else CompressionType.NONE
        with paths[name].open("wb") as f:
            w = Writer(f, compression=comp, chunk_size=4 << 20)
            w.start(profile="ros2", library="bench_read")
            sid = w.register_schema(pc2, "ros2msg", ts2.generate_msgdef(pc2, ros_version=2)[0].encode())
            cid = w.register_channel("/lidar/points", "cdr", sid)
            for i in range(scans):
                stamp = T0 + i * 100_000_000
                data = ts2.serialize_cdr(_cloud(ts2.types, clouds[i % len(clouds)], stamp, False), pc2)
                w.add_message(cid, stamp, data, stamp)
            w.finish()
    with BagWriter(paths["ros1-bag"]) as w:
        conn = w.add_connection("/lidar/points", pc2, typestore=ts1)
        for i in range(scans):
            stamp = T0 + i * 100_000_000
            w.write(
                conn, stamp, ts1.serialize_ros1(_cloud(ts1.types, clouds[i % len(clouds)], stamp, True), pc2)
            )
    return paths


def best(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def read_bytes(path: Path) -> None:
    with path.open("rb") as f:
        while f.read(8 << 20):
            pass


def read_and_decompress(path: Path) -> None:
    """Every record read and every zstd chunk decompressed, nothing parsed: the floor for any MCAP
    reader (a bare loop over record headers; the `mcap` package itself is slower than this)."""
    import struct

    import zstandard

    dec = zstandard.ZstdDecompressor()
    with path.open("rb") as f:
        f.read(8)
        while head := f.read(9):
            op, length = struct.unpack("<BQ", head)
            if op == 0x02:  # footer
                break
            body = f.read(length)
            if op == 0x06:  # chunk: start, end, uncompressed size, crc, compression, records
                size = struct.unpack_from("<Q", body, 16)[0]
                (n,) = struct.unpack_from("<I", body, 28)
                compression = body[32 : 32 + n]
                if compression == b"zstd":
                    dec.decompress(memoryview(body)[32 + n + 8 :], max_output_size=size)


def decode_all(path: Path) -> tuple[int, int]:
    from sgpr_logs.reader import open_log

    n = points = 0
    with open_log(path) as log:
        for scan in log.scans():
            n += 1
            points += scan.num_points
            assert scan.labels is not None
    return n, points


def timed_decode(path: Path) -> tuple[float, float]:
    """Wall and CPU (all threads) seconds of one decode_all."""
    wall, cpu = time.perf_counter(), time.process_time()
    decode_all(path)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=150, help="scans in each log (150: the README figures)")
    ap.add_argument("--keep", type=Path, default=None, help="write the logs here and keep them")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        paths = make_logs(folder, args.scans)
        took = time.perf_counter() - t
        print(f"made {args.scans} scans x {BEAMS * COLUMNS} points (point_step 32) in {took:.1f} s")
        payload_mb = args.scans * BEAMS * COLUMNS * 32 / 1e6
        print(
            f"{'format':<10} {'file MB':>8} {'raw s':>7} {'+decomp s':>9} {'decode s':>8} {'cpu s':>6} "
            f"{'scans/s':>8} {'MB/s':>7} {'ratio':>6}"
        )
        for name, path in paths.items():
            size_mb = path.stat().st_size / 1e6
            n, points = decode_all(path)  # warms the page cache and the type store
            assert n == args.scans
            # Interleaved runs, best of each: the machine is shared, so load hits all alike.
            raws, floors, decs, cpus = [], [], [], []
            for _ in range(5):
                raws.append(best(lambda p=path: read_bytes(p), 1))
                floors.append(
                    best(lambda p=path: read_and_decompress(p), 1) if name == "mcap-zstd" else raws[-1]
                )
                wall, cpu = timed_decode(path)
                decs.append(wall)
                cpus.append(cpu)
            raw, floor, dec, cpu = min(raws), min(floors), min(decs), min(cpus)
            print(
                f"{name:<10} {size_mb:8.1f} {raw:7.3f} {floor:9.3f} {dec:8.3f} {cpu:6.3f} {n / dec:8.1f} "
                f"{payload_mb / dec:7.0f} {dec / floor:6.2f}"
            )
        load = os.getloadavg()[0]
        print(f"{os.cpu_count()} CPUs, load average {load:.1f} during the run (timings are wall clock)")
        print(
            f"MB/s is point payload ({payload_mb:.0f} MB) per decode second; "
            f"{points / args.scans:.0f} finite points a scan; ratio target < 1.5"
        )


if __name__ == "__main__":
    main()
