"""`oebevseg` in this process, for the error paths: the same ``main`` the console script
calls, without a second interpreter start (about 3 s each here, torch and the rclpy .pth)."""

from __future__ import annotations

import subprocess

from oebevseg_ros.cli import main


def run_main(capsys, *argv) -> subprocess.CompletedProcess:
    """Exit code (argparse's SystemExit included), stdout and stderr of ``oebevseg argv``."""
    capsys.readouterr()
    argv = [str(a) for a in argv]
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(argv, code, out, err)
