"""One backend decision per call: ``backend.choose_backend``, made by ``select`` and handed to the op."""

from __future__ import annotations

import pytest
import torch

from geoscaffold_kernels import api, backend, ops, select


def _choose(method="geoscaffold", grid=(4, 4), regions=(2, 2), backend_name="auto", Tq=3, device="cpu"):
    attn = torch.zeros(1, Tq, grid[0] * grid[1], device=device)
    return backend.choose_backend(attn, method=method, grid=grid, regions=regions, backend=backend_name)


def test_decisions():
    assert _choose(backend_name="torch") == "torch"
    assert _choose(backend_name="auto") == "torch"  # CPU tensors: the PyTorch path
    assert _choose(method="random", backend_name="auto") == "torch"
    assert _choose(backend_name="triton") == "triton"  # the interpreter is on in the test session
    with pytest.raises(ValueError, match="64 regions"):
        _choose(grid=(10, 10), regions=(9, 9), backend_name="triton")
    with pytest.raises(ValueError, match="4096 queries"):
        _choose(Tq=4097, backend_name="triton")
    with pytest.raises(ValueError, match="random preset 'stratified_random'"):
        _choose(method="stratified_random", backend_name="triton")


def test_without_the_interpreter_triton_needs_cuda(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        _choose(backend_name="triton")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_auto_takes_the_kernel_on_cuda_within_its_limits():
    assert _choose(device="cuda") == "triton"
    assert _choose(device="cuda", grid=(10, 10), regions=(9, 9)) == "torch"
    assert _choose(device="cuda", method="random") == "torch"


@pytest.mark.parametrize("skip_dispatcher", [True, False], ids=["eager_shortcut", "through_the_op"])
@pytest.mark.parametrize("requested, decided", [("auto", "torch"), ("triton", "triton"), ("torch", "torch")])
def test_select_decides_once_and_the_op_receives_the_decision(monkeypatch, requested, decided,
                                                              skip_dispatcher):
    calls, received = [], []
    real_choose, real_run = backend.choose_backend, ops._run

    def counting_choose(*args, **kwargs):
        calls.append(kwargs["backend"])
        return real_choose(*args, **kwargs)

    def recording_run(*args):
        received.append(args[-1])
        return real_run(*args)

    monkeypatch.setattr(api, "choose_backend", counting_choose)
    monkeypatch.setattr(ops, "choose_backend", counting_choose)
    monkeypatch.setattr(ops, "_run", recording_run)
    monkeypatch.setattr(ops, "dispatcher_can_be_skipped", lambda *tensors: skip_dispatcher)
    attn = torch.rand(2, 3, 5, 32).softmax(-1)
    got = select(attn, keep=5, grid=(4, 4), num_views=2, regions=(2, 2), backend=requested)
    assert calls == [requested]
    assert received == [decided]
    assert got.shape == (2, 10)


def test_the_op_called_directly_with_auto_decides_itself():
    attn = torch.rand(1, 3, 16).softmax(-1)
    direct = torch.ops.geoscaffold.select(attn, None, None, 4, 4, 4, 1, "geoscaffold", 2, 2, 0.2, "auto")
    assert torch.equal(direct, select(attn, keep=4, grid=(4, 4), regions=(2, 2), backend="torch"))
