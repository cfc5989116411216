"""Graph mode (the export's formulations) computes what the eager model computes: the dense
camera sampling, the rigid inverse and the scan in standard operators, each held to its eager
counterpart, and the whole model in graph mode to the eager one."""

import pytest
import torch

from oebevseg_core.engine.examples import random_inputs
from oebevseg_core.models.lifting import cams_T_ego
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.ops import cpu_kernels
from oebevseg_core.ops.graph_mode import graph_forward, in_graph_mode
from oebevseg_core.ops.graph_scan import chunk_steps, graph_scan
from oebevseg_core.ops.selective_scan import selective_scan_batched
from tests.helpers.models import small_config


def scan_inputs(e=3, length=57, d=10, n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return (r(e, length, d), r(e, length, d) - 1, -torch.rand(e, d, n, generator=g) * 2,
            r(e, length, n), r(e, length, n), r(e, d), r(e, d) * 0.1)


@pytest.mark.parametrize("formulation", ["unrolled", "loop"])
@pytest.mark.parametrize("chunk", [None, 1, 7, 57, 100])
def test_graph_scan_matches_the_batched_scan(formulation, chunk):
    args = scan_inputs()
    want = selective_scan_batched(*args)
    got = graph_scan(*args, formulation=formulation, chunk=chunk)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_chunk_steps_minimise_the_sequential_steps():
    for length in (1, 2, 50, 1600, 10_000):
        t = chunk_steps(length)
        cost = lambda k, n=length: 2 * k + -(-n // k)  # noqa: E731
        assert 1 <= t <= length
        assert cost(t) <= min(cost(k) for k in range(1, length + 1)) + 1


def test_graph_scan_refuses_an_unknown_formulation():
    with pytest.raises(ValueError, match="unknown scan formulation 'fancy'"):
        graph_scan(*scan_inputs(), formulation="fancy")
    with pytest.raises(ValueError, match="scan must be one of"):
        with graph_forward("fancy"):
            pass


def test_rigid_inverse_in_graph_mode_equals_the_matrix_inverse():
    E = random_inputs(small_config("c"))[2]
    eager = cams_T_ego(E)
    with graph_forward():
        graph = cams_T_ego(E)
    torch.testing.assert_close(graph, torch.linalg.inv(E)[..., :3, :], rtol=0, atol=1e-5)
    torch.testing.assert_close(eager, torch.linalg.inv(E)[..., :3, :], rtol=0, atol=0)


def test_graph_mode_is_scoped_and_turns_the_cpu_kernels_off():
    x = torch.zeros(1)
    assert not in_graph_mode()
    before = cpu_kernels.available(x)
    with graph_forward():
        assert in_graph_mode()
        assert not cpu_kernels.available(x)
    assert not in_graph_mode()
    assert cpu_kernels.available(x) == before


@pytest.mark.parametrize("modality", ["c", "cr", "cl"])
def test_the_model_in_graph_mode_equals_the_eager_model(modality):
    torch.manual_seed(0)
    model = OEBevSeg(small_config(modality)).eval()
    inputs = random_inputs(model.cfg, batch=2, seed=1)
    with torch.no_grad():
        eager = model(*inputs)
        for formulation in ("unrolled", "loop"):
            with graph_forward(formulation):
                graph = model(*inputs)
            for k in eager:
                torch.testing.assert_close(graph[k], eager[k], rtol=1e-4, atol=1e-4,
                                           msg=f"{k}, {formulation}")
