"""Arrays through shared memory: what the child reads is what was written, blocks grow, and
nothing is left in /dev/shm or warned about after the sender closes."""

import multiprocessing as mp
import subprocess
import sys
import textwrap
from multiprocessing import shared_memory

import numpy as np
import pytest

from live_runtime.shared_arrays import ArrayBlock
from tests.helpers.live import echo_child


def _items(rng, h):
    a = rng.random((2, 3, h, 5)).astype(np.float32)
    return [{"images": a, "t": a[0, 0].T, "flags": rng.random(7) > 0.5},  # .T: not contiguous
            {"grid": rng.integers(-1, 100, (4, 4)).astype(np.int8), "empty": np.zeros((0, 3))}]


def test_a_child_reads_what_was_written_and_a_bigger_frame_gets_a_new_block():
    rng = np.random.default_rng(0)
    ctx = mp.get_context("spawn")
    conn, child_end = ctx.Pipe()
    proc = ctx.Process(target=echo_child, args=(child_end,))
    proc.start()
    block = ArrayBlock()
    try:
        names = []
        for h in (4, 4, 9):  # the same size reuses the block; a bigger one replaces it
            items = _items(rng, h)
            name, layout = block.write(items)
            names.append(name)
            conn.send((name, layout))
            got = conn.recv()
            assert len(got) == len(items)
            for g, w in zip(got, items):
                assert g.keys() == w.keys()
                for k in w:
                    assert g[k].dtype == w[k].dtype and g[k].shape == w[k].shape, k
                    np.testing.assert_array_equal(g[k], w[k])
        assert names[0] == names[1] != names[2]
        with pytest.raises(FileNotFoundError):  # the smaller block was unlinked
            shared_memory.SharedMemory(name=names[0])
    finally:
        conn.send(None)
        proc.join(10)
        block.close()
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=names[2])
    assert block.name is None


def test_object_arrays_are_refused():
    block = ArrayBlock()
    with pytest.raises(TypeError, match="obj"):
        block.write([{"obj": np.array([object()])}])
    assert block.name is None


def test_no_leak_warning_when_sender_and_child_exit():
    """Python 3.11's SharedMemory registers a block with the resource tracker in the child too;
    the tracker is shared with spawned children, so the sender's unlink must leave nothing for
    it to complain about at exit."""
    script = textwrap.dedent("""
        import multiprocessing as mp
        import numpy as np
        from live_runtime.shared_arrays import ArrayBlock
        from tests.helpers.live import echo_child
        if __name__ == "__main__":
            ctx = mp.get_context("spawn")
            conn, end = ctx.Pipe()
            p = ctx.Process(target=echo_child, args=(end,))
            p.start()
            block = ArrayBlock()
            conn.send(block.write([{"a": np.arange(1000.0)}]))
            assert conn.recv()[0]["a"][-1] == 999.0
            conn.send(None)
            p.join(10)
            block.close()
            print("done")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "done", r.stderr
    assert "leaked" not in r.stderr and "resource_tracker" not in r.stderr, r.stderr
