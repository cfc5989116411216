"""A directory of someone's work, and the check that a command left it as it was."""

from __future__ import annotations

from pathlib import Path


def precious(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "thesis.tex").write_text("years of work")
    (d / "sub").mkdir(exist_ok=True)
    (d / "sub" / "data.bin").write_bytes(b"\x01" * 10)
    return d


def intact(d: Path) -> bool:
    return (d / "thesis.tex").read_text() == "years of work" and (d / "sub" / "data.bin").is_file()
