"""The `oebevseg` command line: one module per command group (``data``, ``training``,
``bags``, ``ros``, ``deploy``), each importing what a command needs only when it runs."""

from __future__ import annotations

import argparse
import sys

from oebevseg_ros.cli import bags, data, deploy, ros, training


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oebevseg", description="OE-BevSeg for ROS 2: tools.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (data, bags, ros, training, deploy):
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from oebevseg_core.util.interrupt import Interrupted

    args = build_parser().parse_args(argv)
    out = None
    try:
        out = args.writes(args) if args.writes else None
        if out is None:
            return args.func(args)
        from oebevseg_core.util.lock import output_lock

        with output_lock(out, f"oebevseg {args.command}"):
            return args.func(args)
    except (ValueError, OSError) as e:  # bad input, a full disk, a path we may not write
        print(f"oebevseg {args.command}: error: {_said(e, out)}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"oebevseg {args.command}: {e}", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"oebevseg {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 0


def _said(e: Exception, out) -> str:
    """An error as one line; a full disk that the OS reported without a path names the
    output being written and the room left there."""
    import errno
    import os
    import shutil

    if not isinstance(e, OSError) or e.errno != errno.ENOSPC or e.filename or out is None:
        return str(e)
    where = os.path.abspath(out)
    probe = where
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    free = shutil.disk_usage(probe).free
    return f"no space left on the device of {where} ({free / 2**20:.1f} MiB free) while writing it"
