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
(:func:`_calls_routed`).

Under the whole-call graph's ``compile_blocks=True`` the adaptive norms are compiled code. Served by call count
(a Python counter, outside compilation) each norm would split in two around the served call: its reduction, then
its modulation, each a kernel of its own (3 kernels per norm, 370 norms a B = 1 call, ~1.3 us each on an H200:
session 54's profile). So the norms' ``dense`` Linears are served by **step** instead: the recording ends by
stacking each one's outputs into a ``[steps, B, 3 De]`` table, and a ``[1]`` int64 step index, which the time
MLP's served call sets at the start of every denoise step (one fill kernel per step, in the graph). In compiled
code the served ``forward`` is ``index_select(table, 0, step)``: dynamo traces it (no graph break; the table and
the index are graph inputs, so one graph serves every layer), and inductor fuses the row read into the
modulation, which then joins the reduction. Outside compiled code it serves by count, as before. Serving by step
is also sound where a count would not be: a norm's modulation depends on the step's time alone.

Where the compiled code is traced matters. A norm compiled while recording graph-breaks at its ``dense`` call,
and dynamo then uses that entry for the served class too (the break's callee is not guarded): the norm would go
on splitting, the served ``forward`` compiled on its own, in every later capture of the process. So the table is
recorded with compiled code switched off (:meth:`TimeConditioningTable.record_eagerly`: one call under
``torch.compiler.set_stance("force_eager")``, which also makes its values eager lerobot's, bit for bit), and
:func:`~.graphs.record_graph`'s warm-up serves it: every norm is traced once with the served class, outside the
capture.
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
        time_mlp = [i for i, linear in enumerate(self.linears)
                    if any(linear is getattr(model, name, None) for name in TIME_MLP_NAMES)]
        # the time MLP's first Linear runs once at the start of every denoise step: it sets the step index the
        # norms are served by (None: no time MLP, every Linear served by count)
        self._leader: int | None = time_mlp[0] if time_mlp else None
        self._by_step = [] if self._leader is None else [i for i in range(len(self.linears)) if i not in time_mlp]
        self._stacks: dict[int, Tensor] = {}  # per norm Linear served by step: its outputs, ``[steps, B, 3 De]``
        self._step: Tensor | None = None  # ``[1]`` int64: the denoise step being served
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

        self._stacks, self._step = {}, None
        with _calls_routed(self.linears, recorder, "the time conditioning was recorded"):
            yield self
        self._check_untouched("during the warm-up")
        self._stack_by_step()

    def record_eagerly(self, fn: Callable[[], object]) -> None:
        """Record the table in one call of ``fn`` with every ``torch.compile``'d function run eagerly: nothing
        compiles the routed Linears' recording class (see the module docstring), whatever compiled blocks are
        active around the call."""
        with torch.compiler.set_stance("force_eager"), self.recording():
            fn()

    @property
    def recorded(self) -> bool:
        """Whether a recording was made (and :meth:`serving` has something to serve)."""
        return any(self.outputs)

    @property
    def serves_by_step(self) -> bool:
        """Whether :meth:`serving` serves some Linears by step index (what compiled code traces: a capture must
        then be preceded by a served warm-up, so that dynamo compiles the served norms before, not during it)."""
        return bool(self._stacks)

    def _stack_by_step(self) -> None:
        """Each by-step Linear's recorded outputs stacked (the kept outputs become views of the stack: no copy kept
        twice), and the step index, once the recording is complete."""
        if self._leader is None or not self.outputs[self._leader]:
            return
        steps = len(self.outputs[self._leader])
        for index in self._by_step:
            calls = self.outputs[index]
            if len(calls) != steps or len({_meta(out) for out in calls}) != 1:
                continue  # not one call per step with one shape: served by count
            stack = torch.stack(calls)
            self.outputs[index] = list(stack.unbind(0))
            self._versions[index] = [out._version for out in self.outputs[index]]
            self._stacks[index] = stack
        if self._stacks:
            self._step = torch.zeros(1, dtype=torch.long, device=self.outputs[self._leader][0].device)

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
                if index == self._leader and self._step is not None:
                    self._step.fill_(n)  # a kernel in the graph: every later norm of this step reads its row
                return calls[n]
            return serve

        by_step = {index: (stack, self._step) for index, stack in self._stacks.items()}
        with _calls_routed(self.linears, server, "the time conditioning was served", by_step):
            yield self
        # a Linear served by step in compiled code counts no call (its forward's Python does not run there)
        missing = [f"{_name(linear)} ({n} of {len(calls)})" for index, (linear, n, calls)
                   in enumerate(zip(self.linears, served, self.outputs))
                   if n != len(calls) and not (n == 0 and index in self._stacks)]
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
_TABLE = "_geoscaffold_time_table"  # instance attribute of a Linear served by step: its ``[steps, B, out]`` stack
_STEP = "_geoscaffold_time_step"  # and the table's ``[1]`` step index
_ROUTED_CLASSES: dict[type, type] = {}
_BY_STEP_CLASSES: dict[type, type] = {}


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


def _by_step_class(cls: type) -> type:
    """``cls`` with a ``forward`` that compiled code traces as a read of the instance's :data:`_TABLE` row at
    :data:`_STEP` (no graph break, no kernel of its own once inductor fuses it into the reader), and that
    elsewhere hands the call to the instance's :data:`_ROUTE` callable, as :func:`_routed_class`'s does."""
    by_step = _BY_STEP_CLASSES.get(cls)
    if by_step is None:
        def forward(self: nn.Module, x: Tensor) -> Tensor:
            if torch.compiler.is_compiling():
                table = getattr(self, _TABLE)
                if tuple(x.shape[:-1]) != tuple(table.shape[1:-1]):
                    raise RuntimeError(f"{_name(self)} is served {tuple(table.shape[1:])} per step but called on "
                                       f"{tuple(x.shape)}")
                return torch.index_select(table, 0, getattr(self, _STEP)).squeeze(0)
            return _routed_call(self, x)

        by_step = _BY_STEP_CLASSES[cls] = type(f"TimeServed{cls.__name__}", (cls,), {"forward": forward})
    return by_step


@torch.compiler.disable
def _routed_call(linear: nn.Module, x: Tensor) -> Tensor:
    return linear.__dict__[_ROUTE](x)


@contextlib.contextmanager
def _calls_routed(linears: list[nn.Linear], route: Callable[[int, Callable[[Tensor], Tensor]], Callable],
                  purpose: str, by_step: dict[int, tuple[Tensor, Tensor]] | None = None) -> Iterator[None]:
    """Inside the block, ``linears[i](x)`` returns ``route(i, its own forward)(x)``; for an ``i`` in ``by_step``,
    compiled code reads row ``step`` of ``table`` instead (``by_step[i] = (table, step)``, :func:`_by_step_class`).

    The Linear's class is swapped for :func:`_routed_class`'s on the instance and put back on exit, rather than
    its ``forward`` shadowed by a closure: dynamo guards on the identity of an instance's ``forward`` function,
    so a closure per Linear and per capture would recompile every compiled norm (``compile_blocks=True``) each
    time, while a swapped class is one type for all of them."""
    by_step = by_step or {}
    classes = [type(linear) for linear in linears]
    for index, (linear, cls) in enumerate(zip(linears, classes)):
        if _ROUTE in linear.__dict__:
            raise RuntimeError(f"{_name(linear)} is already routed (a recording inside another); {purpose}")
    for index, (linear, cls) in enumerate(zip(linears, classes)):
        linear.__dict__[_ROUTE] = route(index, cls.forward.__get__(linear))
        if index in by_step:
            linear.__dict__[_TABLE], linear.__dict__[_STEP] = by_step[index]
            linear.__class__ = _by_step_class(cls)
        else:
            linear.__class__ = _routed_class(cls)
    try:
        yield
    finally:
        for linear, cls in zip(linears, classes):
            linear.__class__ = cls
            for name in (_ROUTE, _TABLE, _STEP):
                linear.__dict__.pop(name, None)


def _meta(x: Tensor) -> tuple:
    return tuple(x.shape), x.dtype, x.device


def _name(linear: nn.Linear) -> str:
    return f"Linear({linear.in_features} -> {linear.out_features})"
