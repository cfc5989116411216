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


def count_mismatch(bag: str | Path, reader: AnyReader) -> str | None:
    """Why the messages in ``bag``'s MCAP files (their summaries' statistics) are not the
    number its metadata.yaml lists, or None when they agree (or cannot be counted cheaply:
    a file without a summary)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    found = 0
    for mcap in sorted(Path(bag).glob("*.mcap")):
        try:
            with open(mcap, "rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, OSError, ValueError, EOFError):
            return None  # a damaged file: the CRC check and the reader say so
        if summary is None or summary.statistics is None:
            return None
        found += summary.statistics.message_count
    listed = reader.message_count
    if found == listed:
        return None
    return (f"bag {bag}: its metadata.yaml lists {listed} messages but its MCAP files hold "
            f"{found} (a bag edited or cut after it was written?)")


def checked_messages(reader: AnyReader, bag: str | Path, **kwargs):
    """``reader.messages(**kwargs)``, with a damaged chunk turned into BagError."""
    try:
        yield from reader.messages(**kwargs)
    except (AnyReaderError, ReaderError, OSError, ValueError, KeyError, EOFError) as e:
        raise BagError(f"bag {bag} is damaged: {type(e).__name__}: {e}") from None
