"""Per-stage latency of a lerobot pi0 / pi0.5 ``sample_actions`` call (image encode, prefill, denoise, total).

Each stage is run on its own through lerobot's own entry points, in the order ``sample_actions`` runs
them, so an enabled pruning handle is exercised exactly as in a real call:

- image encode: ``model.embed_prefix`` (SigLIP + projector for every camera slot, and the text embedding);
- prefill: the 2-D/4-D masks and positions (lerobot's ``make_att_2d_masks`` / ``prepare_attention_masks_4d``)
  and ``paligemma_with_expert.forward`` over the prefix with ``use_cache=True``;
- denoise: lerobot's ``euler_integrate`` over ``model.denoise_step`` for ``num_steps`` steps;
- total: ``model.sample_actions`` end to end (measured, not summed).

On CUDA, times come from CUDA events around each stage (median over ``iters`` after ``warmup`` runs);
on CPU from ``time.perf_counter``. :func:`time_whole_call_graph` times the whole call replayed from the
whole-call CUDA graph (``integrations.lerobot.capture_sample_actions``) instead.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

# Minimum timed runs of the prefill stage on CUDA (eager prefills are CPU-launch-bound and noisy; 20 runs of
# ~20 ms cost under half a second).
PREFILL_ITERS = 20


def _model(policy_or_model: Any) -> Any:
    return policy_or_model if hasattr(policy_or_model, "paligemma_with_expert") else policy_or_model.model


class StageRunner:
    """The stages of ``sample_actions`` as separate callables over fixed inputs (see module docstring).

    Args:
        policy_or_model: a pi0 / pi0.5 policy or its inner model.
        model_inputs: ``make_batch(...)["model_inputs"]`` (images, masks, tokens, noise, and state for pi0).
        num_steps: denoising steps (default ``config.num_inference_steps``).
    """

    def __init__(self, policy_or_model: Any, model_inputs: dict[str, Any], num_steps: int | None = None) -> None:
        self.model = _model(policy_or_model)
        self.inputs = model_inputs
        self.num_steps = num_steps or self.model.config.num_inference_steps
        self.is_pi0 = "state" in model_inputs
        self._prefix_args = [model_inputs["images"], model_inputs["img_masks"],
                             model_inputs["lang_tokens" if self.is_pi0 else "tokens"],
                             model_inputs["lang_masks" if self.is_pi0 else "masks"]]

    def encode(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``embed_prefix``: ``(embs [B, P, D], pad_masks [B, P], att_masks [B, P])``."""
        return self.model.embed_prefix(*self._prefix_args)

    def prefill_inputs(self, prefix: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> dict[str, Any]:
        """The keyword arguments ``sample_actions`` passes to the prefix forward."""
        from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

        embs, pad_masks, att_masks = prefix
        mask = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        return {"attention_mask": mask, "position_ids": torch.cumsum(pad_masks, dim=1) - 1,
                "past_key_values": None, "inputs_embeds": [embs, None], "use_cache": True}

    def prefill(self, prefix: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> Any:
        """Masks + prefix forward; returns the KV cache."""
        backbone = self.model.paligemma_with_expert.paligemma.model.language_model
        backbone.config._attn_implementation = "eager"  # what lerobot 0.6.1's sample_actions does
        _, cache = self.model.paligemma_with_expert.forward(**self.prefill_inputs(prefix))
        return cache

    def denoise(self, pad_masks: torch.Tensor, cache: Any) -> torch.Tensor:
        """``num_steps`` Euler steps of ``denoise_step`` from the batch's noise: ``[B, chunk, A]``."""
        from lerobot.policies.common.flow_matching import euler_integrate

        extra = {"state": self.inputs["state"]} if self.is_pi0 else {}

        def step(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_t,
                                           timestep=t, **extra)

        return euler_integrate(step, self.inputs["noise"], self.num_steps)

    def total(self) -> torch.Tensor:
        return self.model.sample_actions(**self.inputs, num_steps=self.num_steps)


def measure(fn: Callable[[], Any], *, device: torch.device | str, warmup: int = 2, iters: int = 5) -> float:
    """Median milliseconds of ``fn()`` (CUDA events on CUDA, ``perf_counter`` elsewhere)."""
    return statistics.median(samples_ms(fn, device=device, warmup=warmup, iters=iters))


def samples_ms(fn: Callable[[], Any], *, device: torch.device | str, warmup: int = 2, iters: int = 5) -> list[float]:
    """Milliseconds of each of ``iters`` timed ``fn()`` runs after ``warmup`` untimed ones (CUDA events on
    CUDA, ``perf_counter`` elsewhere)."""
    device = torch.device(device)
    for _ in range(warmup):
        fn()
    times = []
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        for _ in range(iters):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
    else:
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return times


@torch.no_grad()
def time_stages(policy_or_model: Any, model_inputs: dict[str, Any], *, num_steps: int | None = None,
                warmup: int = 2, iters: int = 5, prefill_fn: Callable[[], Any] | None = None) -> dict[str, float]:
    """Median latency (ms) of each stage of ``sample_actions``.

    Args:
        policy_or_model: a pi0 / pi0.5 policy or its inner model (pruning enabled or not).
        model_inputs: ``make_batch(...)["model_inputs"]``.
        num_steps: denoising steps (default ``config.num_inference_steps``).
        warmup, iters: runs discarded / timed per stage (the prefill: at least ``PREFILL_ITERS`` on CUDA).
        prefill_fn: optional replacement for the prefill stage (e.g. a CUDA-graph replay); timed as is.

    Returns:
        ``{"encode_ms", "prefill_ms", "denoise_ms", "total_ms"}``; ``total_ms`` is ``sample_actions`` end
        to end (or encode + prefill + denoise when ``prefill_fn`` replaces the prefill).
    """
    runner = StageRunner(policy_or_model, model_inputs, num_steps)
    device = model_inputs["noise"].device
    prefix = runner.encode()
    cache = runner.prefill(prefix)
    result = {
        "encode_ms": measure(runner.encode, device=device, warmup=warmup, iters=iters),
        # the prefill is the stage pruning changes and the cheapest one: more runs for a steadier median
        "prefill_ms": measure(prefill_fn or (lambda: runner.prefill(prefix)), device=device, warmup=warmup,
                              iters=max(iters, PREFILL_ITERS) if device.type == "cuda" else iters),
    }
    runner.encode()  # re-record the prefix layout for the cache below (a no-op without pruning)
    cache = runner.prefill(prefix)
    result["denoise_ms"] = measure(lambda: runner.denoise(prefix[1], cache), device=device, warmup=warmup,
                                   iters=iters)
    if prefill_fn is None:
        result["total_ms"] = measure(runner.total, device=device, warmup=warmup, iters=iters)
    else:
        result["total_ms"] = result["encode_ms"] + result["prefill_ms"] + result["denoise_ms"]
    return result


@dataclass
class WholeCallTiming:
    """What :func:`time_whole_call_graph` measured.

    Attributes:
        total_ms: milliseconds of each timed ``sample_actions`` call (``iters`` of them).
        capture_s: seconds of the first call (eager warm-up + capture), ``None`` if nothing was captured.
        eager_reason: ``None`` when every timed call replayed the graph; else why they ran eagerly (CPU
            tensors, a failed capture: ``WholeCallGraph.stats.last``), and ``total_ms`` times the eager call.
        actions: the last timed call's actions, ``[B, chunk, A]`` float32 on the CPU.
    """

    total_ms: list[float]
    capture_s: float | None
    eager_reason: str | None
    actions: torch.Tensor


@torch.no_grad()
def time_whole_call_graph(policy_or_model: Any, model_inputs: dict[str, Any], *, num_steps: int | None = None,
                          warmup: int = 2, iters: int = 5, compile_blocks: bool = False) -> WholeCallTiming:
    """``sample_actions`` end to end under ``capture_sample_actions`` (with whatever pruning handle is enabled):
    one call captures, ``warmup`` replays are discarded, ``iters`` are timed; the capture is undone after.

    Args:
        policy_or_model: a pi0 / pi0.5 policy or its inner model, not already captured.
        model_inputs: ``make_batch(...)["model_inputs"]`` (``noise`` given, so every replay sees the same noise).
        num_steps: denoising steps (default ``config.num_inference_steps``).
        compile_blocks: passed to ``capture_sample_actions`` (inductor-compiled repeated blocks in the graph).
    """
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    model = _model(policy_or_model)
    steps = num_steps or model.config.num_inference_steps
    device = model_inputs["noise"].device

    last: list[torch.Tensor] = []

    def call() -> torch.Tensor:
        last[:] = [model.sample_actions(**model_inputs, num_steps=steps)]
        return last[0]

    with capture_sample_actions(model, max_graphs=1, compile_blocks=compile_blocks) as graphs:
        started = time.perf_counter()
        call()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        captured = bool(graphs.stats.captures)
        capture_s = time.perf_counter() - started if captured else None
        replays_before = graphs.stats.replays
        times = samples_ms(call, device=device, warmup=warmup, iters=iters)
        replayed_all = graphs.stats.replays - replays_before == warmup + iters
        reason = None if replayed_all else graphs.stats.last.removeprefix("eager: ")
    return WholeCallTiming(total_ms=times, capture_s=capture_s, eager_reason=reason, actions=last[0].float().cpu())
