"""Opening and reading bags with one clear error for a damaged one (bag readers of ours go
through here: replay, and bag evaluation)."""

from __future__ import annotations

import sys
from pathlib import Path

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError

from bags.crc import ChunkError, check_chunks
from bags.typestore import TYPESTORE


class BagError(ValueError):
    """A bag that cannot be read; the message names the bag and what is wrong."""


def open_bag(bag: str | Path, verify: bool = True) -> AnyReader:
    """An opened AnyReader of ``bag`` (a rosbag2 directory) with the Jazzy type store; close
    it with ``contextlib.closing`` (``with reader`` would open it again).

    With ``verify`` every MCAP chunk's CRC is checked first (one read of the files): a wrong
    one fails with the chunk's index and byte range; chunks without a CRC (0, "not computed",
    as rosbags writes them) are reported once on stderr, since they cannot be verified."""
    bag = Path(bag)
    if not (bag / "metadata.yaml").is_file():
        raise BagError(f"{bag} is not a rosbag2 directory (no metadata.yaml)")
    if verify:
        for mcap in sorted(bag.glob("*.mcap")):
            try:
                _, missing = check_chunks(mcap)
            except (ChunkError, OSError) as e:
                raise BagError(f"cannot read bag {bag}: {e}") from None
            if missing:
                print(f"warning: {mcap}: {missing} chunk(s) carry no CRC and cannot be "
                      "verified", file=sys.stderr)
    reader = AnyReader([bag], default_typestore=TYPESTORE)
    try:
        reader.open()
    except (AnyReaderError, ReaderError, OSError, ValueError, KeyError, TypeError) as e:
        raise BagError(f"cannot read bag {bag}: {e}") from None
    return reader


def checked_messages(reader: AnyReader, bag: str | Path, **kwargs):
    """``reader.messages(**kwargs)``, with a damaged chunk turned into BagError."""
    try:
        yield from reader.messages(**kwargs)
    except (AnyReaderError, ReaderError, OSError, ValueError, KeyError, EOFError) as e:
        raise BagError(f"bag {bag} is damaged: {type(e).__name__}: {e}") from None
