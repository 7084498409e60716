"""Reads back the offline W&B runs under a directory, for tests/wandb_offline.rs.

Prints one JSON list, the runs in order of their start time, each
``{"id", "name", "group", "dir", "start", "config", "history", "exit_code"}``: the config as the run
holds it after every update (top-level keys, values decoded), each history row as a
dict of decoded values (``_step`` included; NaN and infinities as the strings
"nan", "inf", "-inf", as in the CSV files), and the exit code of the exit record
(null when the file has none). The records are decoded with the `wandb` package's own
protobuf schema (``wandb_internal_pb2.Record``); the file framing is the LevelDB log
format that wandb writes (a 7-byte header ``:W&B``, magic 0xBEE1, version 0, then
records in 32 KiB blocks, each with a CRC-32 of its type and data), checked record by
record so that a misread fails loudly.

Usage: python read_offline.py DIR
"""

import json
import math
import struct
import sys
import zlib
from pathlib import Path

from wandb.proto import wandb_internal_pb2 as pb

BLOCK = 32768
HEADER = 7
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def records(path):
    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:HEADER])
    if (ident, magic, version) != (b":W&B", 0xBEE1, 0):
        raise ValueError(f"{path}: not a W&B transaction log ({ident!r}, {magic:#x}, {version})")
    pos, parts = HEADER, None
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # the tail of a block too short for a header is padding
            pos += left
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos:pos + HEADER])
        if (crc, length, kind) == (0, 0, 0):  # zero padding up to the block's end
            pos += left
            continue
        chunk = data[pos + HEADER:pos + HEADER + length]
        if len(chunk) < length:
            break  # a record cut off by a writer that stopped
        if zlib.crc32(chunk, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF != crc:
            raise ValueError(f"{path}: CRC mismatch at byte {pos}")
        pos += HEADER + length
        if kind == FULL:
            yield chunk
        elif kind == FIRST:
            parts = [chunk]
        elif kind == MIDDLE:
            parts.append(chunk)
        elif kind == LAST:
            parts.append(chunk)
            yield b"".join(parts)
            parts = None
        else:
            raise ValueError(f"{path}: record type {kind} at byte {pos}")


def clean(v):
    """JSON without NaN or infinities: those become the strings "nan", "inf", "-inf"."""
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, list):
        return [clean(x) for x in v]
    return v


def put(target, item):
    """Sets the item's decoded value; a nested key (a media value that wandb stored as
    its fields, e.g. ["video/final", "_type"]) becomes nested dicts."""
    keys = list(item.nested_key) or [item.key]
    for k in keys[:-1]:
        target = target.setdefault(k, {})
    target[keys[-1]] = json.loads(item.value_json)


def read_run(path):
    run = {"dir": str(path.parent), "id": None, "name": None, "group": None, "start": None,
           "config": {}, "history": [], "exit_code": None}
    for raw in records(path):
        r = pb.Record()
        r.ParseFromString(raw)
        kind = r.WhichOneof("record_type")
        if kind == "run":
            run["id"] = r.run.run_id
            run["name"] = r.run.display_name
            run["group"] = r.run.run_group
            run["start"] = r.run.start_time.seconds + r.run.start_time.nanos * 1e-9
            for item in r.run.config.update:
                put(run["config"], item)
        elif kind == "config":
            for item in r.config.update:
                put(run["config"], item)
            for item in r.config.remove:
                run["config"].pop(item.key, None)
        elif kind == "history":
            row = {}
            for item in r.history.item:
                put(row, item)
            run["history"].append(row)
        elif kind == "exit":
            run["exit_code"] = r.exit.exit_code
    run["config"].pop("_wandb", None)
    return run


def main(root):
    runs = [read_run(p) for p in sorted(Path(root).rglob("offline-run-*/run-*.wandb"))]
    runs.sort(key=lambda r: (r["start"] or 0.0, r["dir"]))
    json.dump(clean(runs), sys.stdout, allow_nan=False)


if __name__ == "__main__":
    main(sys.argv[1])
