"""The set-up step that installs the pinned requirements into this environment:
``python -m oebevseg_ros.install_requirements requirements.txt constraints.txt``
(``make venv`` runs it; standard library only, it runs before anything is installed).

pip alone takes minutes here, most of them fetching some 250 index pages one after another.
So pip installs uv (pinned below) and uv installs the requirements with the same pins,
fetching in parallel and byte-compiling as pip does. uv does not read pip's configuration,
so it is given pip's own (``pip config list``: index, extra indexes, find-links,
constraints, from the config files and the PIP_* variables), and picks the best match across
all indexes as pip does. Where pip's configuration holds a setting uv is not told about, or
uv cannot be installed or fails, pip installs everything, as it would without this step.
``OEBEVSEG_INSTALLER=pip`` asks for pip from the start.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

UV = "uv==0.13.15"
# pip settings -> uv flags (each value of a list setting becomes one flag).
AS_FLAGS = {"index-url": "--index-url", "extra-index-url": "--extra-index-url",
            "find-links": "--find-links", "constraint": "--constraint"}
# pip settings that change nothing uv resolves or installs (uv takes the certificate from
# SSL_CERT_FILE, set from pip's cert where it is not set already).
HARMLESS = {"cert", "default-timeout", "timeout", "disable-pip-version-check", "quiet",
            "verbose", "progress-bar", "no-cache-dir", "cache-dir", "root-user-action",
            "no-input", "no-color", "retries", "user-agent"}
PRECEDENCE = {"global": 0, "install": 1, ":env:": 2}  # later wins, as pip reads them


def pip_settings(listing: str) -> dict[str, str]:
    """``pip config list``'s output as setting -> value, the most specific source winning."""
    found: dict[str, tuple[int, str]] = {}
    for line in listing.splitlines():
        m = re.fullmatch(r"(:env:|[\w-]+)\.([\w-]+)=('.*')", line.strip())
        if m is None:
            continue
        section, key, quoted = m.groups()
        value = ast.literal_eval(quoted)  # pip prints repr(): a multi-line value as '\n'
        rank = PRECEDENCE.get(section)
        if rank is None:  # another command's section (pip download, pip wheel, ...)
            continue
        if key not in found or rank >= found[key][0]:
            found[key] = rank, value
    return {k: v for k, (_, v) in found.items()}


def uv_arguments(settings: dict[str, str]) -> tuple[list[str], dict[str, str]] | str:
    """The flags and environment that tell uv what pip is told, or why uv cannot be told."""
    flags, env = ["--index-strategy", "unsafe-best-match"], {}
    for key, value in settings.items():
        if key in AS_FLAGS:
            for item in value.split():
                flags += [AS_FLAGS[key], item]
        elif key == "cert":
            env.setdefault("SSL_CERT_FILE", value)
        elif key in ("timeout", "default-timeout"):
            env["UV_HTTP_TIMEOUT"] = value
        elif key not in HARMLESS:
            return f"pip is configured with {key}={value!r}, which uv is not told"
    return flags, env


def run(cmd: list[str], env: dict[str, str] | None = None) -> int:
    return subprocess.run(cmd, env=None if env is None else os.environ | env).returncode


def install(requirements: Path, constraints: Path) -> int:
    py = sys.executable
    pip = [py, "-m", "pip", "install", "--quiet"]
    both = ["-r", str(requirements), "-c", str(constraints)]
    if os.environ.get("OEBEVSEG_INSTALLER", "uv") != "pip":
        listing = subprocess.run([py, "-m", "pip", "config", "list"], capture_output=True,
                                 text=True).stdout
        told = uv_arguments(pip_settings(listing))
        if isinstance(told, str):
            print(f"install_requirements: {told}: pip installs everything", file=sys.stderr)
        elif run(pip + [UV]) != 0:
            print("install_requirements: uv could not be installed: pip installs everything",
                  file=sys.stderr)
        else:
            flags, env = told
            uv = [str(Path(py).parent / "uv"), "pip", "install", "--quiet", "--python", py,
                  "--compile-bytecode", *flags, *both]
            if run(uv, env) == 0:
                return 0
            print("install_requirements: uv failed (above): pip installs everything",
                  file=sys.stderr)
    return run(pip + both)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m oebevseg_ros.install_requirements REQUIREMENTS CONSTRAINTS",
              file=sys.stderr)
        return 2
    missing = [a for a in argv if not Path(a).is_file()]
    if missing:
        print(f"install_requirements: {missing[0] or 'an empty path'!s} is not a file",
              file=sys.stderr)
        return 2
    try:
        return install(Path(argv[0]), Path(argv[1]))
    except KeyboardInterrupt:
        print("install_requirements: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
