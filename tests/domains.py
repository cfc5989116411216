"""DDS domains for the tests: one per (pytest process, purpose), distinct between the workers
of one parallel run, and clear of 100-199, where ``oebevseg demo`` picks its own."""

from __future__ import annotations

import os

# One slot per group of tests whose nodes must not hear each other's.
SLOTS = ("bev_node", "replay", "record", "package", "sim_time")
_FIRST, _COUNT = 1, 99  # domains 1-99


def ros_domain(purpose: str) -> str:
    """ROS_DOMAIN_ID for ``purpose`` (one of SLOTS) in this pytest process. The workers of one
    pytest-xdist run share their controller's pid and differ in their index, so they never
    meet; two runs on one host rarely do (their controllers' pids pick the block)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # "gw0", "gw1", ... or None
    index = int(worker[2:]) if worker else 0
    run = os.getppid() if worker else os.getpid()
    per_run = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) * len(SLOTS)
    block = run % max(1, _COUNT // per_run)
    return str(_FIRST + (block * per_run + index * len(SLOTS) + SLOTS.index(purpose)) % _COUNT)
