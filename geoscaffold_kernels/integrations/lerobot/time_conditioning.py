"""pi0.5's time conditioning computed once per capture, not in every replay.

pi0.5 conditions its action expert on the denoise time alone. lerobot's ``euler_integrate`` makes each step's
time ``1 + step * dt`` a host constant (the whole-call graph's :class:`~.graphs._HostConstants` checks it is the
same value at every capture); ``embed_suffix`` turns it into ``adarms_cond`` through ``time_mlp_in`` /
``time_mlp_out``; every adaptive RMSNorm of the expert (two per layer and the final norm) turns ``adarms_cond``
into its scale / shift / gate with its own ``dense`` Linear ``[De -> 3 De]``, kept in float32. Nothing there
reads the observation or the noise, so for a given step count those Linears return the same values in every
call. In a replayed B = 1 call they are 370 float32 GEMVs of 6.2 us each, 2.3 ms of a 31 ms call on an H200
(``benchmarks/results/profile_h200.json``, session 45), the longest kernel class after the expert's own GEMMs.

:class:`TimeConditioningTable` records, during the whole-call graph's warm-up, what each of those Linears
returns at each of its calls (one per denoise step), and serves the recorded tensors in the same order during
the capture, so the graph holds no kernel for them and every replay reads the recorded values. Bit for bit:
the warm-up ran the same Linear on the same input the graph would have recorded.

What keeps this honest:

- which Linears (:func:`step_constant_linears`): every adaptive RMSNorm's ``dense``, and the model's
  ``time_mlp_in`` / ``time_mlp_out``, only in a model that has adaptive norms (pi0.5). pi0 has none (its time
  goes through ``action_time_mlp_*`` together with the noisy actions): nothing is recorded there;
- the capture must make the same calls as the warm-up, Linear by Linear, in number, input shape, dtype and
  device, else it raises (the whole-call graph then runs that shape eagerly and says why); a recorded tensor
  that anything modified in place raises too;
- the recorded values belong to the weights at capture time. :meth:`TimeConditioningTable.stale` compares the
  Linears' parameters (identity and version counter: ``load_state_dict`` and any in-place write bump it) with
  those of the capture, a host-side check without a device sync; the whole-call graph makes it before every
  replay and captures again when they changed. A graph of eager kernels reads the live weights anyway.

Every other use of these Linears (eager calls, lerobot's own compile, training) is untouched: the table routes
their calls only inside :meth:`~TimeConditioningTable.recording` and :meth:`~TimeConditioningTable.serving`
(:func:`_calls_routed`). Under the whole-call graph's ``compile_blocks=True`` the adaptive norms are compiled
blocks: the routed ``forward`` is excluded from compilation (``torch.compiler.disable``), so dynamo splits each
norm around it, and the served tensor enters the norm's second half as an input.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Self

import torch
from torch import Tensor, nn

TIME_MLP_NAMES = ("time_mlp_in", "time_mlp_out")  # pi0.5's time MLP (PI05Pytorch attributes, lerobot 0.6)


def step_constant_linears(model: nn.Module) -> list[nn.Linear]:
    """The Linears of ``model`` whose input is a function of the denoise time alone: every adaptive RMSNorm's
    ``dense`` (lerobot's ``PiGemmaRMSNorm`` with a ``cond_dim``), then :data:`TIME_MLP_NAMES`. Empty for a model
    without adaptive norms (pi0)."""
    linears = [module.dense for module in model.modules()
               if getattr(module, "cond_dim", None) is not None and isinstance(getattr(module, "dense", None),
                                                                                nn.Linear)]
    if linears:
        linears += [linear for name in TIME_MLP_NAMES
                    if isinstance(linear := getattr(model, name, None), nn.Linear)]
    return linears


class TimeConditioningTable:
    """What a model's step-constant Linears return in one call, recorded once and served to a capture.

    Args:
        model: the inner ``PI05Pytorch`` (``PI0Pytorch``: an empty table).

    Attributes:
        linears: :func:`step_constant_linears` of the model.
        outputs: per Linear, the tensors it returned at each call of the recorded warm-up
            (``[B, 3 De]`` for a norm's ``dense``, ``[B, De]`` for the time MLP).
    """

    def __init__(self, model: nn.Module) -> None:
        self.linears = step_constant_linears(model)
        self.outputs: list[list[Tensor]] = [[] for _ in self.linears]
        self._inputs: list[list[tuple]] = [[] for _ in self.linears]  # (shape, dtype, device) per call
        self._versions: list[list[int]] = [[] for _ in self.linears]  # each output's version when recorded
        self._weights: list[tuple[nn.Linear, str, Tensor, int]] = []

    def __len__(self) -> int:
        """Recorded calls, all Linears together."""
        return sum(len(calls) for calls in self.outputs)

    @property
    def nbytes(self) -> int:
        """Device memory the recorded outputs hold (kept for as long as the capture that serves them)."""
        return sum(t.numel() * t.element_size() for calls in self.outputs for t in calls)

    @contextlib.contextmanager
    def recording(self) -> Iterator[Self]:
        """Inside the block, every call of a step-constant Linear runs as usual and its output is kept (a
        previous recording is dropped). Raises on exit if a kept output was modified in place meanwhile."""
        self.outputs = [[] for _ in self.linears]
        self._inputs = [[] for _ in self.linears]
        self._versions = [[] for _ in self.linears]
        self._weights = [(linear, name, param, param._version) for linear in self.linears
                         for name, param in linear.named_parameters(recurse=False)]

        def recorder(index: int, forward: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
            def record(x: Tensor) -> Tensor:
                out = forward(x)
                self.outputs[index].append(out)
                self._inputs[index].append(_meta(x))
                self._versions[index].append(out._version)
                return out
            return record

        with _calls_routed(self.linears, recorder, "the time conditioning was recorded"):
            yield self
        self._check_untouched("during the warm-up")

    @contextlib.contextmanager
    def serving(self) -> Iterator[Self]:
        """Inside the block, the n-th call of each step-constant Linear returns its n-th recorded output and runs
        no kernel. Raises (inside the block, or on exit) if the calls differ from the recording's."""
        served = [0] * len(self.linears)

        def server(index: int, forward: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
            linear, calls = self.linears[index], self.outputs[index]

            def serve(x: Tensor) -> Tensor:
                n = served[index]
                if n >= len(calls):
                    raise RuntimeError(f"{_name(linear)} was called {n + 1} times during the capture but "
                                       f"{len(calls)} times during the warm-up: the time conditioning is not "
                                       "the same in every call")
                if _meta(x) != self._inputs[index][n]:
                    raise RuntimeError(f"{_name(linear)}'s input at call {n} is {_meta(x)} during the capture but "
                                       f"{self._inputs[index][n]} during the warm-up")
                served[index] = n + 1
                return calls[n]
            return serve

        with _calls_routed(self.linears, server, "the time conditioning was served"):
            yield self
        missing = [f"{_name(linear)} ({n} of {len(calls)})" for linear, n, calls
                   in zip(self.linears, served, self.outputs) if n != len(calls)]
        if missing:
            raise RuntimeError("the capture made fewer calls than the warm-up of " + ", ".join(missing))
        self._check_untouched("during the capture")

    def stale(self) -> bool:
        """Whether a Linear's parameters changed since the recording (replaced, or written in place: the version
        counter ``load_state_dict`` bumps). Host-side, no device sync."""
        # (``_parameters`` rather than ``getattr``: nn.Module's attribute lookup is the slow part of this check,
        # which every replay makes)
        return any(linear._parameters.get(name) is not param or param._version != version
                   for linear, name, param, version in self._weights)

    def _check_untouched(self, when: str) -> None:
        for linear, calls, versions in zip(self.linears, self.outputs, self._versions):
            if any(out._version != version for out, version in zip(calls, versions)):
                raise RuntimeError(f"an output of {_name(linear)} was modified in place {when}: it cannot be "
                                   "served to later calls")

    def __repr__(self) -> str:
        return f"TimeConditioningTable({len(self.linears)} Linears, {len(self)} recorded calls)"


_ROUTE = "_geoscaffold_time_conditioning"  # instance attribute: where a routed Linear's calls go
_ROUTED_CLASSES: dict[type, type] = {}


def _routed_class(cls: type) -> type:
    """``cls`` with a ``forward`` that hands the call to the instance's :data:`_ROUTE` callable, outside
    ``torch.compile`` (one class per Linear class, so dynamo's guards on the module type hold for every capture)."""
    routed = _ROUTED_CLASSES.get(cls)
    if routed is None:
        @torch.compiler.disable
        def forward(self: nn.Module, x: Tensor) -> Tensor:
            return self.__dict__[_ROUTE](x)

        routed = _ROUTED_CLASSES[cls] = type(f"TimeConditioned{cls.__name__}", (cls,), {"forward": forward})
    return routed


@contextlib.contextmanager
def _calls_routed(linears: list[nn.Linear], route: Callable[[int, Callable[[Tensor], Tensor]], Callable],
                  purpose: str) -> Iterator[None]:
    """Inside the block, ``linears[i](x)`` returns ``route(i, its own forward)(x)``.

    The Linear's class is swapped for :func:`_routed_class`'s on the instance and put back on exit, rather than
    its ``forward`` shadowed by a closure: dynamo guards on the identity of an instance's ``forward`` function,
    so a closure per Linear and per capture would recompile every compiled norm (``compile_blocks=True``) each
    time, while a swapped class is one type for all of them."""
    classes = [type(linear) for linear in linears]
    for index, (linear, cls) in enumerate(zip(linears, classes)):
        if _ROUTE in linear.__dict__:
            raise RuntimeError(f"{_name(linear)} is already routed (a recording inside another); {purpose}")
        linear.__dict__[_ROUTE] = route(index, cls.forward.__get__(linear))
        linear.__class__ = _routed_class(cls)
    try:
        yield
    finally:
        for linear, cls in zip(linears, classes):
            linear.__class__ = cls
            linear.__dict__.pop(_ROUTE, None)


def _meta(x: Tensor) -> tuple:
    return tuple(x.shape), x.dtype, x.device


def _name(linear: nn.Linear) -> str:
    return f"Linear({linear.in_features} -> {linear.out_features})"
