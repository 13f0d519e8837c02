"""Reads the records of a TensorBoard event file (TFRecord framing) for tests."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Iterator


def read_records(path: Path) -> Iterator[bytes]:
    """Each record's payload: u64 length, u32 masked CRC of it, payload, u32 masked CRC."""
    data = Path(path).read_bytes()
    i = 0
    while i + 12 <= len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        yield data[i + 12 : i + 12 + n]
        i += 12 + n + 4
