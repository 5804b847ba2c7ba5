"""Mutations of MCAP, ROS 1 bag and ROS 2 bag-folder logs for benchmarks/fuzz_logs.py.

Each mutator takes a `random.Random`, the case's copy of the seed log (a file, or a bag folder) and
its container kind, changes that copy and returns a one-line description. Blind mutators change
bytes anywhere; structural ones parse the container to hit record lengths, counts and fields;
content ones rewrite the log with the container's own writer (mcap, rosbags) or edit db3 rows.
Same Random state, same bytes out.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Callable
from pathlib import Path

MCAP_MAGIC = b"\x89MCAP0\r\n"
NASTY_U32 = (0, 1, 2, 3, 7, 255, 65535, 2**31 - 1, 2**31, 2**32 - 2, 2**32 - 1)
NASTY_U64 = (*NASTY_U32, 2**40, 2**62, 2**63 - 1, 2**63, 2**64 - 1)


# ---------------------------------------------------------------- helpers


def data_file(path: Path, kind: str) -> Path:
    """The file of a log that holds its messages (a bag folder's .db3 / .mcap)."""
    if path.is_file():
        return path
    want = ".db3" if kind == "ros2-db3" else ".mcap"
    return sorted(p for p in path.iterdir() if p.suffix == want)[0]


def _nasty(rng: random.Random, old: int, table: tuple[int, ...], bits: int) -> int:
    choice = rng.randrange(4)
    if choice == 0:
        return rng.choice(table)
    if choice == 1:
        return max(0, min(2**bits - 1, old + rng.choice((-2, -1, 1, 2, 8))))
    if choice == 2:
        return min(2**bits - 1, old * rng.choice((2, 16, 1000)))
    return rng.getrandbits(bits)


def _rand_bytes(rng: random.Random, n: int) -> bytes:
    fill = rng.randrange(3)
    if fill == 0:
        return bytes([rng.choice((0, 0xFF))]) * n
    return bytes(rng.getrandbits(8) for _ in range(n))


def random_name(rng: random.Random) -> str:
    """A topic or type name: empty, very long, odd characters, a real one's near miss."""
    pool = [
        "",
        "/",
        "//",
        " ",
        "/lidar/points ",
        "/\u00e9t\u00e9/\u2603",
        "/a" * rng.randint(50, 400),
        "\x00",
        "/odom",
        "/tf",
        "/lidar/points",
        "sensor_msgs/msg/PointCloud2",
        "sensor_msgs/PointCloud2",
        "nav_msgs/msg/Odometry",
        "tf2_msgs/msg/TFMessage",
        "std_msgs/msg/String",
        "foo/msg/Bar",
        "".join(chr(rng.randrange(32, 0x2FF)) for _ in range(rng.randint(1, 20))),
    ]
    return rng.choice(pool)


# ---------------------------------------------------------------- blind


def bitflip(rng: random.Random, path: Path, kind: str) -> str:
    f = data_file(path, kind)
    buf = bytearray(f.read_bytes())
    n = rng.choice((1, 1, 2, 4, 16, 64))
    spots = sorted(rng.randrange(len(buf) * 8) for _ in range(n))
    for bit in spots:
        buf[bit // 8] ^= 1 << (bit % 8)
    f.write_bytes(bytes(buf))
    return f"{n} bits flipped in {f.name} (first at byte {spots[0] // 8})"


def byte_run(rng: random.Random, path: Path, kind: str) -> str:
    f = data_file(path, kind)
    buf = bytearray(f.read_bytes())
    n = rng.choice((1, 4, 8, 64, 512, 4096))
    at = rng.randrange(len(buf))
    op = rng.choice(("overwrite", "insert", "delete"))
    if op == "overwrite":
        buf[at : at + n] = _rand_bytes(rng, len(buf[at : at + n]))
    elif op == "insert":
        buf[at:at] = _rand_bytes(rng, n)
    else:
        del buf[at : at + n]
    f.write_bytes(bytes(buf))
    return f"{op} {n} bytes at {at} of {f.name}"


def truncate(rng: random.Random, path: Path, kind: str) -> str:
    f = data_file(path, kind)
    size = f.stat().st_size
    at = rng.choice((0, 1, 7, 8, 12, 13, 16, rng.randrange(size), rng.randrange(size), size - 1, size - 8))
    with f.open("r+b") as fh:
        fh.truncate(max(0, at))
    return f"{f.name} truncated to {max(0, at)} of {size} bytes"


# ---------------------------------------------------------------- MCAP records


def mcap_records(buf: bytes, start: int = 8, end: int | None = None) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of the well-formed records from `start`."""
    end = len(buf) if end is None else end
    out = []
    pos = start
    while pos + 9 <= end:
        op = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        if pos + 9 + length > end:
            break
        out.append((pos, op, length))
        pos += 9 + length
    return out


def mcap_record_length(rng: random.Random, path: Path, kind: str) -> str:
    f = data_file(path, kind)
    buf = bytearray(f.read_bytes())
    recs = mcap_records(buf)
    if not recs:
        return bitflip(rng, path, kind)
    pos, op, length = rng.choice(recs)
    new = _nasty(rng, length, NASTY_U64, 64)
    struct.pack_into("<Q", buf, pos + 1, new)
    f.write_bytes(bytes(buf))
    return f"MCAP record op 0x{op:02x} at {pos}: length {length} -> {new}"


_CHUNK_FIELDS = {
    "message_start_time": 0,
    "message_end_time": 8,
    "uncompressed_size": 16,
    "records_length": -1,
}


def mcap_chunk_field(rng: random.Random, path: Path, kind: str) -> str:
    f = data_file(path, kind)
    buf = bytearray(f.read_bytes())
    chunks = [r for r in mcap_records(buf) if r[1] == 0x06]
    if not chunks:
        return mcap_record_length(rng, path, kind)
    pos, _, _ = rng.choice(chunks)
    body = pos + 9
    (clen,) = struct.unpack_from("<I", buf, body + 28)
    comp = bytes(buf[body + 32 : body + 32 + clen]).decode(errors="replace")
    name = rng.choice(
        (
            "message_start_time",
            "message_end_time",
            "uncompressed_size",
            "uncompressed_crc",
            "compression",
            "compression_length",
            "records_length",
        )
    )
    if name == "uncompressed_crc":
        struct.pack_into("<I", buf, body + 24, rng.getrandbits(32))
        new: object = "random"
    elif name == "compression_length":
        new = _nasty(rng, clen, NASTY_U32, 32)
        struct.pack_into("<I", buf, body + 28, new)
    elif name == "compression":
        new = rng.choice(("", "lz4", "zstd", "bz2", "zst4"))[: max(clen, 0)].ljust(clen, "x")
        buf[body + 32 : body + 32 + clen] = new.encode()
    else:
        off = _CHUNK_FIELDS[name]
        at = body + 32 + clen if off < 0 else body + off
        (old,) = struct.unpack_from("<Q", buf, at)
        new = _nasty(rng, old, NASTY_U64, 64)
        struct.pack_into("<Q", buf, at, new)
    f.write_bytes(bytes(buf))
    return f"MCAP chunk at {pos} ({comp}): {name} -> {new}"


def _decompress(comp: str, data: bytes, size: int) -> bytes:
    if comp == "":
        return data
    if comp == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if comp == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(comp)


def mcap_flatten(buf: bytes) -> bytes:
    """The same records unchunked, without indexes or summary: a valid linear MCAP to mutate."""
    out = [MCAP_MAGIC]
    for pos, op, length in mcap_records(buf):
        body = buf[pos + 9 : pos + 9 + length]
        if op == 0x06:
            (usize,) = struct.unpack_from("<Q", body, 16)
            (clen,) = struct.unpack_from("<I", body, 28)
            comp = body[32 : 32 + clen].decode()
            (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
            inner = _decompress(comp, body[40 + clen : 40 + clen + rlen], usize)
            out += [inner[p : p + 9 + n] for p, _, n in mcap_records(inner, 0)]
        elif op in (
            0x01,
            0x03,
            0x04,
            0x05,
            0x09,
            0x0B,
        ):  # header, schema, channel, message, attachment, metadata
            out.append(buf[pos : pos + 9 + length])
    out.append(b"\x0f" + struct.pack("<QI", 4, 0))  # data end
    out.append(b"\x02" + struct.pack("<QQQI", 20, 0, 0, 0))  # footer: no summary
    out.append(MCAP_MAGIC)
    return b"".join(out)


def mcap_records_shuffle(rng: random.Random, path: Path, kind: str) -> str:
    """Swap, duplicate or delete records, at the top level or among a flattened file's records."""
    f = data_file(path, kind)
    buf = f.read_bytes()
    flat = rng.random() < 0.6
    if flat:
        buf = mcap_flatten(buf)
    recs = mcap_records(buf)
    if len(recs) < 3:
        return bitflip(rng, path, kind)
    pieces = [buf[p : p + 9 + n] for p, _, n in recs]
    tail = buf[recs[-1][0] + 9 + recs[-1][2] :]
    op = rng.choice(("swap", "duplicate", "delete", "length"))
    i = rng.randrange(1, len(pieces))
    j = rng.randrange(1, len(pieces))
    what = f"op 0x{pieces[i][0]:02x} #{i}"
    if op == "swap":
        pieces[i], pieces[j] = pieces[j], pieces[i]
        what += f" with op 0x{pieces[i][0]:02x} #{j}"
    elif op == "duplicate":
        pieces.insert(j, pieces[i])
    elif op == "delete":
        del pieces[i]
    else:
        rec = bytearray(pieces[i])
        new = _nasty(rng, len(rec) - 9, NASTY_U64, 64)
        struct.pack_into("<Q", rec, 1, new)
        pieces[i] = bytes(rec)
        what += f" length -> {new}"
    f.write_bytes(buf[:8] + b"".join(pieces) + tail)
    return f"MCAP{' flattened' if flat else ''}: {op} record {what}"


# ---------------------------------------------------------------- PointCloud2 messages


def pc2_slots(data: bytes, ros1: bool) -> dict[str, tuple[int, str]] | None:
    """Byte offsets and struct formats of a serialised PointCloud2's layout fields."""
    try:
        if ros1:
            base, pos, end = 0, 12, "<"
            align = lambda p, n: p  # noqa: E731
        else:
            base, pos = 4, 4
            end = "<" if data[1] == 1 else ">"
            align = lambda p, n: base + (p - base + n - 1) // n * n  # noqa: E731
            pos += 8
        pos = align(pos, 4)
        (n,) = struct.unpack_from(end + "I", data, pos)
        pos += 4 + n
        slots: dict[str, tuple[int, str]] = {}
        for name in ("height", "width", "field_count"):
            pos = align(pos, 4)
            slots[name] = (pos, end + "I")
            pos += 4
        (count,) = struct.unpack_from(end + "I", data, slots["field_count"][0])
        for k in range(min(count, 64)):
            pos = align(pos, 4)
            (n,) = struct.unpack_from(end + "I", data, pos)
            pos += 4 + n
            pos = align(pos, 4)
            slots[f"field{k}.offset"] = (pos, end + "I")
            pos += 4
            slots[f"field{k}.datatype"] = (pos, "B")
            pos += 1
            pos = align(pos, 4)
            slots[f"field{k}.count"] = (pos, end + "I")
            pos += 4
        slots["is_bigendian"] = (pos, "B")
        pos += 1
        for name in ("point_step", "row_step", "data_length"):
            pos = align(pos, 4)
            slots[name] = (pos, end + "I")
            pos += 4
        return slots if pos <= len(data) else None
    except struct.error:
        return None


def pc2_plan(rng: random.Random) -> tuple[str, Callable[[int], int], str]:
    """Which layout field to change and how (the same change is applied to each cloud chosen)."""
    name = rng.choice(
        (
            "height",
            "width",
            "field_count",
            "is_bigendian",
            "point_step",
            "row_step",
            "data_length",
            "field.offset",
            "field.datatype",
            "field.count",
            "field.offset",
            "field.datatype",
        )
    )
    if name.startswith("field."):
        name = f"field{rng.randrange(6)}{name[5:]}"
    if name.endswith("datatype") or name == "is_bigendian":
        value = rng.choice((0, 1, 2, 5, 7, 8, 9, 10, 255))
        return name, lambda old: value, f"= {value}"
    mode = rng.randrange(4)
    if mode == 0:
        value = rng.choice(NASTY_U32)
        return name, lambda old: value, f"= {value}"
    if mode == 1:
        delta = rng.choice((-4, -1, 1, 2, 4, 16))
        return name, lambda old: max(0, min(2**32 - 1, old + delta)), f"{delta:+d}"
    if mode == 2:
        factor = rng.choice((2, 3, 100))
        return name, lambda old: min(2**32 - 1, old * factor), f"x{factor}"
    return name, lambda old: old // 2, "/2"


def pc2_mutate(data: bytes, ros1: bool, plan: tuple[str, Callable[[int], int], str]) -> bytes:
    slots = pc2_slots(data, ros1)
    name, fn, _ = plan
    if slots is None or name not in slots:
        return data
    pos, fmt = slots[name]
    buf = bytearray(data)
    (old,) = struct.unpack_from(fmt, buf, pos)
    struct.pack_into(fmt, buf, pos, fn(old) & (0xFF if fmt == "B" else 0xFFFFFFFF))
    return bytes(buf)


# ---------------------------------------------------------------- content rewrites


JSON_VALUES = (float("inf"), float("-inf"), -1, 0, 2**64, -(2**63), 1.5, "x", "FLOAT64", None, [], {}, True)


def json_plan(rng: random.Random) -> tuple[int, object]:
    """Which leaf of a JSON message to change (index into its sorted leaves) and the new value."""
    return rng.randrange(1 << 16), rng.choice((*JSON_VALUES, "<drop>"))


def json_mutate(data: bytes, plan: tuple[int, object]) -> bytes:
    """One leaf of a JSON message (foxglove.PointCloud) set to a nasty value or removed."""
    import json

    obj = json.loads(data)
    leaves: list[tuple[object, object]] = []

    def walk(node) -> None:
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, value in items:
            if key == "data" and isinstance(value, str):
                leaves.append((node, key))
                continue
            leaves.append((node, key))
            walk(value)

    walk(obj)
    if not leaves:
        return data
    node, key = leaves[plan[0] % len(leaves)]
    if plan[1] == "<drop>":
        node.pop(key)  # type: ignore[union-attr]
    else:
        node[key] = plan[1]  # type: ignore[index]
    return json.dumps(obj).replace("-Infinity", "-1e400").replace("Infinity", "1e400").encode()


def _content_plan(rng: random.Random, topics: list[str], clouds: list[str]) -> dict:
    what = rng.choice(("pc2", "pc2", "pc2", "topic", "type", "drop", "duplicate", "stamps"))
    pool = clouds if what == "pc2" and clouds else topics
    plan: dict = {"what": what, "topic": rng.choice(pool) if pool else "", "all": rng.random() < 0.6}
    if what == "pc2":
        plan["pc2"] = pc2_plan(rng)
        plan["json"] = json_plan(rng)
    elif what in ("topic", "type"):
        plan["name"] = random_name(rng)
    elif what == "drop":
        plan["share"] = rng.choice((0.1, 0.5, 0.9, 1.0))
    elif what == "stamps":
        plan["stamps"] = rng.choice(("zero", "equal", "reverse", "random"))
    return plan


def _describe(plan: dict) -> str:
    extra = {
        "pc2": lambda: (
            f"{plan['pc2'][0]} {plan['pc2'][2]} (JSON: leaf {plan['json'][0]} = {plan['json'][1]!r})"
        ),
        "topic": lambda: f"-> {plan['name']!r}",
        "type": lambda: f"-> {plan['name']!r}",
        "drop": lambda: f"{plan['share']:.0%}",
        "stamps": lambda: plan["stamps"],
        "duplicate": lambda: "",
    }[plan["what"]]()
    scope = "every message" if plan["all"] else "one message"
    return f"{plan['what']} {extra} on {plan['topic']!r} ({scope})"


def _apply_messages(
    rng: random.Random, msgs: list[list], plan: dict, ros1: bool, clouds: set[str], json_topics: set[str]
) -> list[list]:
    """msgs: [topic, log_time, data]; a content plan applied in place (topic/type renames excluded)."""
    idx = [k for k, m in enumerate(msgs) if m[0] == plan["topic"]]
    if not idx:
        return msgs
    chosen = idx if plan["all"] else [rng.choice(idx)]
    what = plan["what"]
    if what == "pc2" and plan["topic"] in json_topics:
        for k in chosen:
            msgs[k][2] = json_mutate(msgs[k][2], plan["json"])
    elif what == "pc2" and plan["topic"] in clouds:
        for k in chosen:
            msgs[k][2] = pc2_mutate(msgs[k][2], ros1, plan["pc2"])
    elif what == "drop":
        gone = set(k for k in chosen if rng.random() < plan["share"])
        msgs = [m for k, m in enumerate(msgs) if k not in gone]
    elif what == "duplicate":
        for k in sorted(chosen, reverse=True):
            msgs.insert(k, list(msgs[k]))
    elif what == "stamps":
        times = [msgs[k][1] for k in chosen]
        new = {
            "zero": [1] * len(times),
            "equal": [times[0]] * len(times),
            "reverse": times[::-1],
            "random": [rng.randrange(1, 2**62) for _ in times],
        }[plan["stamps"]]
        for k, t in zip(chosen, new, strict=True):
            msgs[k][1] = t
    return msgs


def mcap_rewrite(rng: random.Random, path: Path, kind: str) -> str:
    """Read with the mcap library, change content, write back with random writer options."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    f = data_file(path, kind)
    with f.open("rb") as fh:
        reader = make_reader(fh)
        schemas: dict[int, object] = {}
        channels: dict[int, object] = {}
        msgs: list[list] = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None:
                schemas[schema.id] = schema
            channels[channel.id] = channel
            msgs.append([channel.topic, message.log_time, message.data, channel.id])
    topics = sorted({c.topic for c in channels.values()})
    cloud_topics = {
        c.topic
        for c in channels.values()
        if c.schema_id in schemas and schemas[c.schema_id].name.endswith(("PointCloud2", "PointCloud"))
    }
    json_topics = {c.topic for c in channels.values() if c.message_encoding == "json"}
    plan = _content_plan(rng, topics, sorted(cloud_topics))
    if plan["what"] not in ("topic", "type"):
        msgs = _apply_messages(rng, msgs, plan, False, cloud_topics, json_topics)
    opts = dict(
        compression=rng.choice((CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE)),
        use_chunking=rng.random() < 0.8,
        repeat_channels=rng.random() < 0.7,
        repeat_schemas=rng.random() < 0.7,
        use_statistics=rng.random() < 0.8,
        use_summary_offsets=rng.random() < 0.8,
        chunk_size=rng.choice((4096, 1 << 20)),
    )
    tmp = f.with_suffix(".tmp")
    with tmp.open("wb") as out:
        w = Writer(out, **opts)
        w.start(profile="ros2", library="fuzz")
        sids = {}
        for sid, s in sorted(schemas.items()):
            name = s.name
            if plan["what"] == "type" and any(
                c.topic == plan["topic"] and c.schema_id == sid for c in channels.values()
            ):
                name = plan["name"]
            sids[sid] = w.register_schema(name=name, encoding=s.encoding, data=s.data)
        cids = {}
        for cid, c in sorted(channels.items()):
            topic = plan["name"] if plan["what"] == "topic" and c.topic == plan["topic"] else c.topic
            cids[cid] = w.register_channel(
                topic=topic,
                message_encoding=c.message_encoding,
                schema_id=sids.get(c.schema_id, 0),
                metadata=c.metadata,
            )
        for _, t, data, cid in msgs:
            w.add_message(cids[cid], log_time=t, data=data, publish_time=t)
        w.finish()
    tmp.replace(f)
    flags = ",".join(k for k, v in opts.items() if v is False)
    return f"MCAP rewrite: {_describe(plan)}; writer {opts['compression'].name.lower()} off:{flags or '-'}"
