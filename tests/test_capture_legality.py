"""What a CUDA-graph capture of the whole ``sample_actions`` cannot contain, checked on CPU.

A capture fails (or, worse, bakes in stale host data) on a device-to-host copy or scalar read (``.item()``,
``.cpu()``, ``nonzero``) and on a host-to-device copy that is not served from the warm-up. The real capture
needs a GPU (tests/test_gpu_fast_path.py); here the tiny pi0.5 runs with *fake* CUDA tensors
(``FakeTensorMode``: shapes and devices, no data, no GPU), through the same warm-up / serve sequence as
``graphs.record_graph``, under a mode that records every operation a capture forbids.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator
from typing import Any

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils._python_dispatch import TorchDispatchMode

pytest.importorskip("lerobot")

from lerobot_fixtures import NUM_STEPS, batch_for, tiny_policy

from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning
from geoscaffold_kernels.integrations.lerobot.graphs import _HostConstants
from geoscaffold_kernels.integrations.lerobot.padding import plan_for_batch

_SCALAR_READS = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.nonzero.default,
                 torch.ops.aten.equal.default}


class _ForbiddenInCapture(TorchDispatchMode):
    """Records device-to-host copies and scalar reads of device tensors (both sync the host)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        on_device = [a for a in args if isinstance(a, torch.Tensor) and a.device.type != "cpu"]
        if func in _SCALAR_READS and on_device:
            self.seen.append(str(func))
        elif (func is torch.ops.aten._to_copy.default and on_device
              and torch.device(kwargs.get("device") or args[0].device).type == "cpu"):
            self.seen.append("device-to-host copy")
        return func(*args, **kwargs)


@contextlib.contextmanager
def _fake_cuda() -> Iterator[None]:
    """Fake CUDA tensors, with ``torch.tensor(..., device=cuda)`` behaving as on a GPU machine: without a GPU,
    FakeTensorMode builds such tensors on the host and moves them where every mode sees the move; with one,
    the move is hidden from modes (which is what ``_HostConstants`` must undo)."""
    with FakeTensorMode(allow_non_fake_inputs=True):
        lift_cpu_only = torch._C._only_lift_cpu_tensors()
        torch._C._set_only_lift_cpu_tensors(False)
        try:
            yield
        finally:
            torch._C._set_only_lift_cpu_tensors(lift_cpu_only)


def _to(value: Any, device: str) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, list):
        return [_to(item, device) for item in value]
    return value


def _capture_on_fake_cuda(policy: Any, inputs: dict[str, Any], time_table: Any = None, merge: bool = False
                          ) -> tuple[_HostConstants, list[str], Any, Any]:
    """``record_graph``'s sequence (warm-up recording constants and ``time_table``, then the "capture" serving
    them) with fake CUDA tensors, the action expert's projections stacked with ``merge`` (once the model is on
    the device, as the whole-call graph stacks what the model holds at capture); returns the constants, what the
    capture did that a real one could not, and both outputs."""
    from geoscaffold_kernels.integrations.lerobot.merged_projections import MergedProjections

    constants = _HostConstants()
    forbidden = _ForbiddenInCapture()
    recording, serving = ((time_table.recording(), time_table.serving()) if time_table is not None
                          else (contextlib.nullcontext(), contextlib.nullcontext()))
    with _fake_cuda():
        policy.model.to("cuda")
        inputs = {name: _to(value, "cuda") for name, value in inputs.items()}
        merged = MergedProjections(policy).active() if merge else contextlib.nullcontext()
        with merged:
            with constants, recording:
                warm = policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
            with constants.serve(), serving, forbidden:
                captured = policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
    return constants, forbidden.seen, warm, captured


@pytest.mark.parametrize("pruning", ["unpruned", "unpruned+prefix_in_place", "geoscaffold", "fastv",
                                     "geoscaffold+drop_padding", "unpruned+prefix_in_place+images_together",
                                     "geoscaffold+drop_padding+images_together", "unpruned+prefix_in_place+time",
                                     "geoscaffold+drop_padding+images_together+time", "unpruned+prefix_in_place+time+merged",
                                     "geoscaffold+time+merged", "unpruned+prefix_in_place+time+merged+kv",
                                     "geoscaffold+drop_padding+time+kv"])
def test_the_whole_call_needs_no_host_sync_and_every_constant_is_served(pruning: str) -> None:
    from geoscaffold_kernels.integrations.lerobot.images_together import images_encoded_together
    from geoscaffold_kernels.integrations.lerobot.prefix_in_place import prefix_read_in_place
    from geoscaffold_kernels.integrations.lerobot.time_conditioning import TimeConditioningTable

    policy = copy.deepcopy(tiny_policy())
    batch = batch_for(policy)
    handle = None
    from geoscaffold_kernels.integrations.lerobot.suffix_in_place import suffix_written_in_place

    pruning, kv = pruning.removesuffix("+kv"), pruning.endswith("+kv")  # suffix_in_place=True
    pruning, merge = pruning.removesuffix("+merged"), pruning.endswith("+merged")
    pruning, timed = pruning.removesuffix("+time"), pruning.endswith("+time")
    pruning, together = pruning.removesuffix("+images_together"), pruning.endswith("+images_together")
    # what WholeCallGraph records an unpruned call under (its default prefix_in_place=True)
    reading = prefix_read_in_place(policy.model) if pruning == "unpruned+prefix_in_place" else contextlib.nullcontext()
    plan: DropPlan | None = None
    if not pruning.startswith("unpruned"):
        method, _, drop = pruning.partition("+")
        if drop:
            inputs = batch["model_inputs"]
            vision = policy.model.paligemma_with_expert.paligemma.config.vision_config
            plan = plan_for_batch(inputs["img_masks"], inputs["masks"], (vision.image_size // vision.patch_size) ** 2)
        handle = enable_pruning(policy, ratio=0.8, method=method, drop_padding=bool(drop), drop_plan=plan)
    # encode_images_together=True: installed after the pruning seam, as WholeCallGraph does while recording
    encoding = (images_encoded_together(policy.model, plan.views if plan is not None else None) if together
                else contextlib.nullcontext())
    with reading, encoding, suffix_written_in_place() if kv else contextlib.nullcontext():
        table = TimeConditioningTable(policy.model) if timed else None  # precompute_time_conditioning=True
        constants, forbidden, warm, captured = _capture_on_fake_cuda(policy, batch["model_inputs"], table, merge)

    assert forbidden == []
    assert constants.constants, "lerobot builds its masks and time steps with torch.tensor(device=...)"
    assert constants._next == len(constants.constants)  # the capture made every copy the warm-up made
    assert captured.device.type == "cuda" and captured.shape == warm.shape
    if timed:  # every step-constant Linear recorded once per step (and served as often, else serving() raised)
        assert table.linears and len(table) == len(table.linears) * NUM_STEPS
    if handle is not None:  # the pruned path ran: the prefix the action expert reads is shorter
        assert handle.last_lengths[-1] < handle.last_lengths[0]


def test_host_constants_see_torch_tensor_on_a_device_and_refuse_other_values() -> None:
    constants = _HostConstants()
    before = torch._C._only_lift_cpu_tensors()
    with _fake_cuda():
        with constants:
            recorded = torch.tensor([1.0, 2.0], device="cuda")
        assert len(constants.constants) == 1
        with constants.serve():
            assert torch.tensor([1.0, 2.0], device="cuda") is recorded
            with pytest.raises(RuntimeError, match="did not make"):
                torch.tensor([1.0, 2.0], device="cuda")
        with constants.serve(), pytest.raises(RuntimeError, match="differs"):
            torch.tensor([1.0, 2.0, 3.0], device="cuda")
        assert not torch._C._only_lift_cpu_tensors()  # restored on exit
    assert torch._C._only_lift_cpu_tensors() == before


def test_the_check_sees_a_host_sync() -> None:
    forbidden = _ForbiddenInCapture()
    with FakeTensorMode(allow_non_fake_inputs=True):
        x = torch.ones(3, device="cuda")
        with forbidden:
            x.cpu()
            with pytest.raises(Exception):  # noqa: B017 - fake tensors refuse the read after it is recorded
                x.sum().item()
    assert forbidden.seen == ["device-to-host copy", str(torch.ops.aten._local_scalar_dense.default)]


@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_the_pruned_transformers_forward_needs_no_host_sync(method: str) -> None:
    """The OpenVLA-OFT path (one pass, SDPA, no mask): what tests/test_transformers_gpu.py captures on a GPU."""
    pytest.importorskip("transformers")
    from transformers_fixtures import GRID, VIEWS, VISUAL_START, tiny_decoder

    from geoscaffold_kernels.integrations.transformers import enable_pruning as enable_decoder_pruning

    model = tiny_decoder("llama", "sdpa")
    forbidden = _ForbiddenInCapture()
    with _fake_cuda(), torch.no_grad():
        model.to("cuda")
        embeds = torch.randn(2, 1 + VIEWS * GRID[0] * GRID[1] + 12, model.config.hidden_size, device="cuda")
        with enable_decoder_pruning(model, visual_start=VISUAL_START, num_views=VIEWS, grid=GRID, keep=5,
                                    method=method) as handle:
            model(inputs_embeds=embeds, use_cache=False)  # warm-up
            with forbidden:
                logits = model(inputs_embeds=embeds, use_cache=False).logits
            assert handle.last_indices.shape == (2, VIEWS * 5)
    assert forbidden.seen == []
    assert logits.device.type == "cuda" and logits.shape[:2] == embeds.shape[:2]
