"""TFRecord files without TensorFlow: the record framing TFRecordDataset / TFRecordWriter use.

Each record is `uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)`,
little-endian, with CRC-32C (Castagnoli) masked as ((crc >> 15) | (crc << 17)) + 0xa282ead8. What a
record holds (here a serialized tf.train.Example) is the caller's business: tensorflow_datasets parses
and serializes those in NumPy (example_parser.ExampleParserNp, example_serializer) without TensorFlow.

CRC-32C comes from the `google_crc32c` C extension where installed (GB/s), else from a table-driven
NumPy-free fallback in pure Python (a few MB/s: correct, but slow for large datasets).
"""
from __future__ import annotations

import os
import struct
from typing import BinaryIO, Iterator

from svla_jax.data.errors import ShardReadError

_MASK_DELTA = 0xA282EAD8

def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
        table.append(crc)
    return tuple(table)


_TABLE = _crc_table()


def crc32c_python(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data` in pure Python (the fallback; a few MB/s)."""
    crc = 0xFFFFFFFF
    table = _TABLE
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    import google_crc32c

    def crc32c(data: bytes) -> int:
        """CRC-32C (Castagnoli) of `data` (google_crc32c's C extension)."""
        return google_crc32c.value(data)

    FAST_CRC = True
except ImportError:  # pragma: no cover - depends on the environment
    crc32c = crc32c_python
    FAST_CRC = False


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C of `data`."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


class TFRecordWriter:
    """Appends records to a TFRecord file (a context manager, like tf.io.TFRecordWriter)."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._file: BinaryIO | None = open(self.path, "wb")

    def write(self, record: bytes) -> None:
        if self._file is None:
            raise ValueError(f"TFRecordWriter for {self.path} is closed")
        header = struct.pack("<Q", len(record))
        self._file.write(header + struct.pack("<I", masked_crc32c(header)) + record
                         + struct.pack("<I", masked_crc32c(record)))

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "TFRecordWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_records(path: str | os.PathLike, skip: int = 0, take: int | None = None,
                 verify: bool = True) -> Iterator[bytes]:
    """The records of the TFRecord file `path`, from record `skip` on, at most `take` of them.

    Skipped records are not read, only seeked over. `verify` checks every CRC. A truncated file or a
    CRC mismatch raises ShardReadError naming the file, the record and the byte offset.
    """
    path = os.fspath(path)
    taken = 0
    with open(path, "rb") as handle:
        index = 0
        while take is None or taken < take:
            offset = handle.tell()
            header = handle.read(12)
            if not header:
                return
            if len(header) < 12:
                raise ShardReadError(f"{path}: truncated record header at byte {offset} (record {index})")
            length, length_crc = struct.unpack("<QI", header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise ShardReadError(f"{path}: corrupt length of record {index} at byte {offset} (CRC mismatch)")
            if index < skip:
                handle.seek(length + 4, os.SEEK_CUR)
                index += 1
                continue
            body = handle.read(length + 4)
            if len(body) < length + 4:
                raise ShardReadError(f"{path}: record {index} at byte {offset} is truncated "
                                     f"({len(body)} of {length + 4} bytes)")
            record = body[:length]
            if verify and masked_crc32c(record) != struct.unpack("<I", body[length:])[0]:
                raise ShardReadError(f"{path}: corrupt data in record {index} at byte {offset} (CRC mismatch)")
            yield record
            taken += 1
            index += 1
