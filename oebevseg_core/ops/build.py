"""The set-up step that builds the CPU kernels now: ``python -m oebevseg_core.ops.build``
(``make venv`` runs it). Without a compiler it says so and exits 0: the package works
without them, on the pure-PyTorch paths."""

from __future__ import annotations

import os
import sys

from oebevseg_core.ops import cpu_kernels


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if os.environ.get("OEBEVSEG_CPU_KERNELS", "1") == "0":
        print("CPU kernels: turned off by OEBEVSEG_CPU_KERNELS=0")
        return 0
    try:
        path = cpu_kernels.build(verbose="-v" in argv)
    except KeyboardInterrupt:
        print("CPU kernels: interrupted; nothing built (the next use builds them)",
              file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"CPU kernels: not built ({e}); the pure-PyTorch paths will be used",
              file=sys.stderr)
        return 0
    print(f"CPU kernels: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
