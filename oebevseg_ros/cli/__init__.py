"""The `oebevseg` command line: one module per command group (``data``, ``training``,
``bags``, ``ros``), each importing what a command needs only when it runs."""

from __future__ import annotations

import argparse
import sys

from oebevseg_ros.cli import bags, data, ros, training


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oebevseg", description="OE-BevSeg for ROS 2: tools.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (data, bags, ros, training):
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from oebevseg_core.util.interrupt import Interrupted

    args = build_parser().parse_args(argv)
    try:
        out = args.writes(args) if args.writes else None
        if out is None:
            return args.func(args)
        from oebevseg_core.util.lock import output_lock

        with output_lock(out, f"oebevseg {args.command}"):
            return args.func(args)
    except (ValueError, OSError) as e:  # bad input, a full disk, a path we may not write
        print(f"oebevseg {args.command}: error: {e}", file=sys.stderr)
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
