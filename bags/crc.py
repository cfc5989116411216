"""Chunk CRCs for MCAP files: rosbags' writer leaves every chunk's CRC at 0 (not computed),
so a damaged bag would read as fine. ``add_chunk_crcs`` fills them in place after writing;
``check_chunks`` recomputes them and names the first chunk that does not match. rosbags'
reader and the mcap library (``validate_crcs=True``) then verify them too.

MCAP layout (mcap.dev spec): magic, then records ``opcode u8, length u64, content``; a Chunk
(0x06) is ``start u64, end u64, uncompressed_size u64, uncompressed_crc u32, compression
string, records_length u64, records``.
"""

from __future__ import annotations

import mmap
import struct
from binascii import crc32
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_FOOTER = 0x06, 0x02


class ChunkError(ValueError):
    """A chunk whose CRC does not match its data."""


def _chunks(buf):
    """(index, record offset, crc offset, start, end, compression, data) per chunk."""
    if bytes(buf[:8]) != MAGIC:
        raise ChunkError("not an MCAP file (bad magic)")
    pos, index, n = 8, 0, len(buf)
    while pos + 9 <= n:
        op, length = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
        body = pos + 9
        if body + length > n:
            raise ChunkError(f"record at byte {pos} runs past the end of the file "
                             f"({length} bytes, file {n})")
        if op == OP_CHUNK:
            start, end, size, _ = struct.unpack_from("<QQQI", buf, body)
            clen = struct.unpack_from("<I", buf, body + 28)[0]
            compression = bytes(buf[body + 32:body + 32 + clen]).decode()
            rlen = struct.unpack_from("<Q", buf, body + 32 + clen)[0]
            data_at = body + 40 + clen
            yield index, pos, body + 24, start, end, compression, size, data_at, rlen
            index += 1
        if op == OP_FOOTER:
            return
        pos = body + length


def _uncompressed(buf, compression: str, size: int, data_at: int, rlen: int) -> bytes:
    data = buf[data_at:data_at + rlen]
    if compression == "":
        return data
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

    return DECOMPRESSORS[compression](bytes(data), size)


def add_chunk_crcs(path: str | Path) -> int:
    """Write each chunk's CRC32 into ``path`` in place; returns the number of chunks."""
    with open(path, "r+b") as f, mmap.mmap(f.fileno(), 0) as buf:
        count = 0
        for _, _, crc_at, _, _, comp, size, data_at, rlen in list(_chunks(buf)):
            struct.pack_into("<I", buf, crc_at, crc32(_uncompressed(buf, comp, size, data_at,
                                                                    rlen)))
            count += 1
        buf.flush()
    return count


def check_chunks(path: str | Path) -> tuple[int, int]:
    """Raise ChunkError naming the first chunk whose CRC is wrong. Returns (chunks verified,
    chunks without a CRC); a CRC of 0 means "not computed" in MCAP, so those cannot be."""
    path = Path(path)
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        count = missing = 0
        for index, pos, crc_at, start, end, comp, size, data_at, rlen in _chunks(buf):
            want = struct.unpack_from("<I", buf, crc_at)[0]
            try:
                got = crc32(_uncompressed(buf, comp, size, data_at, rlen))
            except Exception as e:  # noqa: BLE001 - a chunk that does not decompress
                raise ChunkError(f"{path.name}: chunk {index} (bytes {pos}..{data_at + rlen})"
                                 f" does not decompress: {e}") from None
            if want == 0:
                missing += 1
                continue
            if got != want:
                raise ChunkError(f"{path.name}: chunk {index} (bytes {pos}..{data_at + rlen}, "
                                 f"messages {start}..{end} ns) fails its CRC check: "
                                 "the bag is damaged")
            count += 1
    return count, missing
