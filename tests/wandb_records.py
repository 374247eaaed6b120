"""Reads the records of an offline wandb run file (``run-<id>.wandb``) without a wandb server.

The file is a LevelDB-style log (the format wandb writes): a 7-byte header (``:W&B``, magic,
version), then 32 KiB blocks of chunks ``crc32 (4) | length (2, little-endian) | type (1) | data``,
where type 1 is a whole record and 2, 3, 4 its first, middle and last chunk. Each record is a
``wandb_internal_pb2.Record`` protobuf.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

from google.protobuf.message import DecodeError
from waiting import wait_for
from wandb.proto import wandb_internal_pb2

BLOCK = 32 * 1024
HEADER = 7
CHUNK_HEADER = 7


def records(path: Path) -> Iterator[wandb_internal_pb2.Record]:
    """Every record of the run file ``path``, in order."""
    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a wandb run file"
    offset, pending = HEADER, b""
    while offset + CHUNK_HEADER <= len(data):
        room = BLOCK - offset % BLOCK
        if room < CHUNK_HEADER:  # a block's tail too short for a chunk is padding
            offset += room
            continue
        _, length, kind = struct.unpack("<IHB", data[offset : offset + CHUNK_HEADER])
        chunk = data[offset + CHUNK_HEADER : offset + CHUNK_HEADER + length]
        offset += CHUNK_HEADER + length
        if kind == 0 and length == 0:
            continue
        pending += chunk
        if kind in (1, 4):  # a whole record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            pending = b""
            yield record


def finished_records(path: Path) -> list[wandb_internal_pb2.Record]:
    """The records of the run file ``path`` once wandb has written its last one (``exit``).

    ``run.finish()`` can return before wandb's service process has written the file out (it writes
    it when the run's stream closes): on a loaded machine a reader right after ``finish`` finds it
    short, even without its ``run`` record. This waits for the file's end instead.
    """
    found: list[wandb_internal_pb2.Record] = []

    def ends_with_exit() -> bool:
        try:
            found[:] = records(path)
        except (AssertionError, DecodeError):  # not even the header yet, or a record cut short
            return False
        return bool(found) and found[-1].WhichOneof("record_type") == "exit"

    wait_for(ends_with_exit, f"wandb writing the exit record of {path}")
    return found
