"""ROS 1 bag and ROS 2 bag-folder mutations for benchmarks/fuzz_logs.py (see fuzz_mutations.py)."""

from __future__ import annotations

import random
import sqlite3
import struct
from pathlib import Path

from fuzz_mutations import (
    NASTY_U32,
    NASTY_U64,
    _apply_messages,
    _content_plan,
    _describe,
    _nasty,
    _rand_bytes,
    bitflip,
    data_file,
    pc2_mutate,
    pc2_plan,
    random_name,
)

ROS1_MAGIC = b"#ROSBAG V2.0\n"


def ros1_rewrite(rng: random.Random, path: Path, kind: str) -> str:
    """Read with rosbags, change content, write back (uncompressed, bz2 or lz4 chunks)."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(path) as reader:
        conns = list(reader.connections)
        msgs = [[c.topic, t, bytes(d), c.id] for c, t, d in reader.messages()]
    topics = sorted({c.topic for c in conns})
    clouds = {c.topic for c in conns if c.msgtype.endswith("PointCloud2")}
    plan = _content_plan(rng, topics, sorted(clouds))
    if plan["what"] not in ("topic", "type"):
        msgs = _apply_messages(rng, msgs, plan, True, clouds, set())
    comp = rng.choice((None, "BZ2", "LZ4"))
    tmp = path.with_name("rewrite.tmp")
    w = Writer(tmp)
    if comp:
        w.set_compression(Writer.CompressionFormat[comp])
    with w:
        out = {}
        for c in conns:
            topic = plan["name"] if plan["what"] == "topic" and c.topic == plan["topic"] else c.topic
            mtype = plan["name"] if plan["what"] == "type" and c.topic == plan["topic"] else c.msgtype
            if "/msg/" not in mtype and mtype.count("/") == 1:
                mtype = mtype.replace("/", "/msg/")
            try:
                out[c.id] = w.add_connection(
                    topic,
                    mtype,
                    msgdef=c.msgdef.data,
                    md5sum=c.digest,
                    callerid=c.ext.callerid,
                    latching=c.ext.latching,
                )
            except Exception:  # rosbags refuses the name: keep the original
                out[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
        for _, t, data, cid in sorted(msgs, key=lambda m: m[1]) if plan["what"] != "stamps" else msgs:
            w.write(out[cid], max(0, min(t, 2**63 - 1)), data)
    tmp.replace(path)
    return f"ROS 1 rewrite: {_describe(plan)}; chunks {comp or 'none'}"


# ---------------------------------------------------------------- ROS 1 records


def ros1_records(
    buf: bytes, start: int, end: int
) -> list[tuple[int, int, dict[bytes, tuple[int, int]], int]]:
    """(offset, header length, {field: (value offset, value length)}, data length) of records."""
    out = []
    pos = start
    while pos + 8 <= end:
        (hl,) = struct.unpack_from("<I", buf, pos)
        if pos + 8 + hl > end:
            break
        fields: dict[bytes, tuple[int, int]] = {}
        p = pos + 4
        while p + 4 <= pos + 4 + hl:
            (n,) = struct.unpack_from("<I", buf, p)
            kv = bytes(buf[p + 4 : p + 4 + n])
            key = kv.split(b"=", 1)[0]
            fields[key] = (p + 4 + len(key) + 1, n - len(key) - 1)
            p += 4 + n
        (dl,) = struct.unpack_from("<I", buf, pos + 4 + hl)
        if pos + 8 + hl + dl > end:
            break
        out.append((pos, hl, fields, dl))
        pos += 8 + hl + dl
    return out


def ros1_all_records(buf: bytes) -> list[tuple[int, int, dict[bytes, tuple[int, int]], int]]:
    """Top-level records and those inside uncompressed chunks."""
    top = ros1_records(buf, len(ROS1_MAGIC), len(buf))
    inner = []
    for pos, hl, fields, dl in top:
        comp = fields.get(b"compression")
        if comp and buf[comp[0] : comp[0] + comp[1]] == b"none":
            data = pos + 8 + hl
            inner += ros1_records(buf, data, data + dl)
    return top + inner


def ros1_field(rng: random.Random, path: Path, kind: str) -> str:
    """A record's header length, data length, op or another header field set to a nasty value."""
    buf = bytearray(path.read_bytes())
    recs = ros1_all_records(buf)
    if not recs:
        return bitflip(rng, path, kind)
    pos, hl, fields, dl = rng.choice(recs)
    (op_at, _) = fields.get(b"op", (pos, 0))
    op = buf[op_at]
    target = rng.choice(("header_len", "data_len", "field", "field", "op"))
    if target == "header_len":
        new = _nasty(rng, hl, NASTY_U32, 32)
        struct.pack_into("<I", buf, pos, new)
    elif target == "data_len":
        new = _nasty(rng, dl, NASTY_U32, 32)
        struct.pack_into("<I", buf, pos + 4 + hl, new)
    elif target == "op" and b"op" in fields:
        new = rng.choice((0, 1, 2, 3, 4, 5, 6, 7, 8, 255))
        buf[op_at] = new
    else:
        key = rng.choice(sorted(fields))
        at, n = fields[key]
        target = f"field {key.decode(errors='replace')}"
        if n in (4, 8) and key not in (b"topic", b"type", b"md5sum", b"compression"):
            (old,) = struct.unpack_from("<I" if n == 4 else "<Q", buf, at)
            new = _nasty(rng, old, NASTY_U32 if n == 4 else NASTY_U64, 8 * n)
            struct.pack_into("<I" if n == 4 else "<Q", buf, at, new)
        else:
            raw = _rand_bytes(rng, n) if rng.random() < 0.5 else random_name(rng).encode()[:n].ljust(n, b"_")
            buf[at : at + n] = raw
            new = raw[:24]
    path.write_bytes(bytes(buf))
    return f"ROS 1 record op {op} at {pos}: {target} -> {new!r}"


def ros1_records_shuffle(rng: random.Random, path: Path, kind: str) -> str:
    buf = path.read_bytes()
    recs = ros1_records(buf, len(ROS1_MAGIC), len(buf))
    if len(recs) < 3:
        return bitflip(rng, path, kind)
    pieces = [buf[p : p + 8 + hl + dl] for p, hl, _, dl in recs]
    op = rng.choice(("swap", "duplicate", "delete"))
    i, j = rng.randrange(1, len(pieces)), rng.randrange(1, len(pieces))
    if op == "swap":
        pieces[i], pieces[j] = pieces[j], pieces[i]
    elif op == "duplicate":
        pieces.insert(j, pieces[i])
    else:
        del pieces[i]
    path.write_bytes(buf[: len(ROS1_MAGIC)] + b"".join(pieces) + buf[recs[-1][0] + len(pieces[-1]) :])
    return f"ROS 1 top-level records: {op} #{i} / #{j}"


# ---------------------------------------------------------------- ROS 2 bag folders


def db3_rows(rng: random.Random, path: Path, kind: str) -> str:
    """Edit the sqlite3 tables of a ROS 2 bag: rows deleted, duplicated, renamed, data changed."""
    db = data_file(path, kind)
    con = sqlite3.connect(db)
    try:
        topics = con.execute("SELECT id, name, type FROM topics").fetchall()
        tid, tname, ttype = rng.choice(topics)
        op = rng.choice(
            (
                "topic_name",
                "topic_type",
                "delete_messages",
                "duplicate_messages",
                "topic_id",
                "timestamps",
                "data",
                "pc2",
                "pc2",
                "delete_topic",
                "drop_table",
            )
        )
        if op == "topic_name":
            con.execute("UPDATE topics SET name=? WHERE id=?", (random_name(rng), tid))
        elif op == "topic_type":
            con.execute("UPDATE topics SET type=? WHERE id=?", (random_name(rng), tid))
        elif op == "delete_messages":
            con.execute("DELETE FROM messages WHERE topic_id=? AND abs(random()) % 3 = 0", (tid,))
        elif op == "duplicate_messages":
            con.execute(
                "INSERT INTO messages (topic_id, timestamp, data) "
                "SELECT topic_id, timestamp, data FROM messages WHERE topic_id=?",
                (tid,),
            )
        elif op == "topic_id":
            con.execute(
                "UPDATE messages SET topic_id=? WHERE id IN (SELECT id FROM messages "
                "WHERE topic_id=? LIMIT 3)",
                (rng.choice((0, 999, -1)), tid),
            )
        elif op == "timestamps":
            con.execute(
                "UPDATE messages SET timestamp=? WHERE topic_id=?", (rng.choice((0, -1, 2**63 - 1)), tid)
            )
        elif op == "data":
            rows = con.execute("SELECT id, data FROM messages WHERE topic_id=?", (tid,)).fetchall()
            if rows:
                mid, data = rng.choice(rows)
                cut = rng.randrange(len(data) + 1)
                con.execute("UPDATE messages SET data=? WHERE id=?", (data[:cut], mid))
        elif op == "pc2":
            clouds = [t for t in topics if t[2].endswith("PointCloud2")] or [topics[0]]
            tid, tname, ttype = rng.choice(clouds)
            plan = pc2_plan(rng)
            rows = con.execute("SELECT id, data FROM messages WHERE topic_id=?", (tid,)).fetchall()
            for mid, data in rows if rng.random() < 0.6 else rows[:1]:
                con.execute("UPDATE messages SET data=? WHERE id=?", (pc2_mutate(data, False, plan), mid))
            op = f"pc2 {plan[0]} {plan[2]}"
        elif op == "delete_topic":
            con.execute("DELETE FROM topics WHERE id=?", (tid,))
        else:
            con.execute(f"DROP TABLE {rng.choice(('messages', 'topics'))}")
        con.commit()
    finally:
        con.close()
    for extra in (
        db.with_name(db.name + "-wal"),
        db.with_name(db.name + "-shm"),
        db.with_name(db.name + "-journal"),
    ):
        extra.unlink(missing_ok=True)
    return f"db3 {op} on topic {tname!r} ({ttype})"


def metadata_yaml(rng: random.Random, path: Path, kind: str) -> str:
    """Change a ROS 2 bag folder's metadata.yaml (counts, storage, file list) or remove it."""
    meta = path / "metadata.yaml"
    text = meta.read_text()
    op = rng.choice(("message_count", "storage", "files", "remove", "garbage", "truncate", "version"))
    if op == "message_count":
        text = text.replace("message_count:", f"message_count: {rng.choice((0, -1, 10**12))} #", 1)
    elif op == "storage":
        for name in ("sqlite3", "mcap"):
            text = text.replace(f"storage_identifier: {name}", f"storage_identifier: {random_name(rng)!r}")
    elif op == "files":
        text = text.replace(
            "relative_file_paths:\n", "relative_file_paths:\n  - ../../etc/passwd\n  - missing.db3\n", 1
        )
    elif op == "remove":
        meta.unlink()
        return "metadata.yaml removed"
    elif op == "garbage":
        text = "{[: \x00 !!python/object:os.system\n" + text
    elif op == "truncate":
        text = text[: rng.randrange(len(text))]
    else:
        text = text.replace("version:", f"version: {rng.choice((0, 99, 'x'))} #", 1)
    meta.write_text(text)
    return f"metadata.yaml {op}"
