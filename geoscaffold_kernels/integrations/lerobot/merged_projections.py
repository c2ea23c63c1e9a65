"""The action expert's projections that share an input, run as one GEMM while a whole-call graph records.

In the denoise loop of a B = 1 call the action expert multiplies 51 tokens by 1024-wide weights: every GEMM is
small, and each costs about the same few microseconds whatever its width (an H200 profile of the replayed call,
``benchmarks/results/profile_h200.json``: k / v 4.0 us each, q 7.0, gate / up 4.9 each, of 17 ms of denoise).
Per expert layer and step, ``q_proj`` / ``k_proj`` / ``v_proj`` read the same normed hidden states, and so do
``gate_proj`` / ``up_proj``: one GEMM against the weights stacked along their output features does the work of
three (two), and the outputs are column slices of it.

:class:`MergedProjections` stacks each such group's weights once, into one ``[sum of out_features, in_features]``
tensor, and makes the Linears' own parameters row views of it (contiguous: eager code, ``state_dict`` and
``load_state_dict`` see the same tensors with the same values, and in-place loads update the stack).
:meth:`MergedProjections.active` routes the calls: the group's first Linear computes the stacked GEMM, returns
its slice and keeps the others' for the same input tensor (identity), which the next Linears of the group return
instead of computing; a Linear called with any other input computes its own GEMM, so the result never depends on
the caller's order, only the speed does.

Not bit for bit: the stacked GEMM gives each output the same dot product, but cuBLAS (or inductor) may choose
another kernel, and with it another order of the float32 sums, for the wider problem. So it is opt-in
(``capture_sample_actions(merge_projections=True)``), like ``encode_images_together``.

Which Linears (``scope``): ``"expert"`` (the default) merges the action expert's (``gemma_expert``);
``"all"`` also the prefill language model's (PaliGemma's Gemma: q / k / v, gate / up of every decoder layer)
and the vision tower's (SigLIP: q / k / v, with their biases). A pruned prefill runs the language model's at
150-350 rows, where a GEMM is bound by reading its 8-67 MB weight and cuBLAS's pick for the narrower problem
reads it below the card's bandwidth (``benchmarks/bench_expert_gemms.py --model vlm``); an unpruned prefill's
~1000 rows run the stacked gate / up slower, so above :data:`LANGUAGE_MLP_MAX_ROWS` rows they run apart; SigLIP's three float32
q / k / v GEMMs per layer were 0.87 ms of an H100 call (``results/profile_h100.json``). Under ``compile_blocks=True`` the MLPs are compiled
blocks; dynamo traces the routing (one graph, the stacked weight an input, no graph break). The anchor layer's
query recomputation (``prefill.anchor_selection``) calls ``q_proj`` on a tensor of its own: as the group's first
member it runs the stacked GEMM there (k / v columns computed and dropped, once a call).

:meth:`MergedProjections.intact` says whether every Linear's parameters are still views of their stack (a
``model.to(...)`` or an assigned ``nn.Parameter`` replaces them; then the stack is stale), which the whole-call
graph checks before every replay. :meth:`MergedProjections.undo` gives each parameter its own storage back.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor, nn

from .seam import resolve_model

# (module class name, the Linears of one group in call order), in lerobot 0.6's action expert and language model
GROUPS = (("GemmaAttention", ("q_proj", "k_proj", "v_proj")), ("GemmaMLP", ("gate_proj", "up_proj")),
          ("SiglipAttention", ("q_proj", "k_proj", "v_proj")))
SCOPES = ("expert", "all")  # whose projections MergedProjections stacks (module docstring)
# Above this many rows the language model's gate / up run apart: on an H100 (session 49,
# results/gemms_vlm_h100.json) the stacked [32768, 2048] GEMM took 56.0 us against 2 x 29.8 apart at 162 rows,
# 117.9 against 118.7 at 560 and 221.7 against 199.5 at 968 (an unpruned 3-slot prefill: 0.4 ms slower a call)
LANGUAGE_MLP_MAX_ROWS = 512
_GROUP = "_geoscaffold_projection_group"  # instance attribute of a routed Linear: its ProjectionGroup


class ProjectionGroup:
    """Linears that read one input, with their weights stacked (and the slices of one call kept).

    Attributes:
        members: the Linears, in the order their module calls them.
        weight: ``[sum of out_features, in_features]`` (each member's weight is a row view of it).
        bias: ``[sum of out_features]`` or None (all members with a bias, or none).
        splits: each member's ``out_features``.
        max_rows: above this many input rows (all dims but the last) every member runs its own GEMM (on its
            view of the stack): where the stacked problem is slower (None: always stacked).
    """

    def __init__(self, members: list[nn.Linear], max_rows: int | None = None) -> None:
        self.members = members
        self.max_rows = max_rows
        self.splits = [m.out_features for m in members]
        first = members[0]
        self.weight = torch.cat([m.weight.detach() for m in members])
        self.bias = torch.cat([m.bias.detach() for m in members]) if first.bias is not None else None
        rows = 0
        # (module, name, parameter, where its data must start): what intact() compares, cheaply, every replay
        self._views: list[tuple[nn.Linear, str, Tensor, int]] = []
        for m, n in zip(members, self.splits):
            m.weight.data = self.weight[rows:rows + n]
            self._views.append((m, "weight", m.weight, m.weight.data_ptr()))
            if self.bias is not None:
                m.bias.data = self.bias[rows:rows + n]
                self._views.append((m, "bias", m.bias, m.bias.data_ptr()))
            rows += n
        self._input: Tensor | None = None
        self._parts: tuple[Tensor, ...] = ()
        self._next = 0

    def intact(self) -> bool:
        """Whether every member's parameters are still views of the stack (the same ``nn.Parameter`` objects,
        their data where the stacking put it: ``model.to(...)`` moves the data, an assignment replaces the
        object)."""
        return all(module._parameters.get(name) is param and param.data_ptr() == start
                   for module, name, param, start in self._views)

    def undo(self) -> None:
        """Each member's parameters in their own storage again (same values)."""
        if not self.intact():
            return  # replaced since: nothing of ours left to undo
        for m in self.members:
            m.weight.data = m.weight.detach().clone()
            if m.bias is not None:
                m.bias.data = m.bias.detach().clone()

    def call(self, index: int, linear: nn.Linear, x: Tensor) -> Tensor:
        """``linear(x)`` for member ``index``: the first member runs the stacked GEMM and keeps the other slices
        for this ``x``; a later member takes its slice when called on the same ``x`` next, else runs its own."""
        if self.max_rows is not None and x.numel() > self.max_rows * x.shape[-1]:  # static shapes: no sync
            return torch.nn.functional.linear(x, linear.weight, linear.bias)
        if index == 0:
            parts = torch.nn.functional.linear(x, self.weight, self.bias).split(self.splits, dim=-1)
            self._input, self._parts, self._next = x, parts, 1
            return parts[0]
        if self._input is x and self._next == index:
            part = self._parts[index]
            self._next += 1
            if self._next == len(self.members):
                self._input, self._parts = None, ()
            return part
        return torch.nn.functional.linear(x, linear.weight, linear.bias)


def _groups(root: nn.Module, mlp_max_rows: int | None = None) -> list[tuple[list[nn.Linear], int | None]]:
    """Every group of :data:`GROUPS` under ``root``, each with its ``max_rows`` (``mlp_max_rows`` for the
    MLPs' gate / up, None for the rest)."""
    found = []
    for module in root.modules():
        for class_name, names in GROUPS:
            if type(module).__name__ != class_name:
                continue
            members = [getattr(module, name, None) for name in names]
            if not all(type(m) is nn.Linear for m in members):
                continue
            if len({(m.in_features, m.weight.dtype, m.weight.device, m.bias is None) for m in members}) == 1:
                found.append((members, mlp_max_rows if class_name == "GemmaMLP" else None))
    return found


_ROUTED: dict[int, type] = {}


def _routed_linear(index: int) -> type:
    """``nn.Linear`` whose call goes to its :class:`ProjectionGroup` as member ``index`` (one class per position,
    so that dynamo's guards on the module type hold for every layer and capture)."""
    routed = _ROUTED.get(index)
    if routed is None:
        def forward(self: nn.Linear, x: Tensor) -> Tensor:
            return self.__dict__[_GROUP].call(index, self, x)

        routed = _ROUTED[index] = type(f"MergedLinear{index}", (nn.Linear,), {"forward": forward})
    return routed


class MergedProjections:
    """The action expert's projection groups of a pi0.5 / pi0 model, stacked (see the module docstring).

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or the inner model.
        scope: ``"expert"`` (the action expert's groups) or ``"all"`` (the language model's too).

    Raises ``ValueError`` for an unknown scope, or when the expert has no group to merge.
    """

    def __init__(self, policy: Any, scope: str = "expert") -> None:
        if scope not in SCOPES:
            raise ValueError(f"scope must be one of {SCOPES}, got {scope!r}")
        model = resolve_model(policy)
        expert = model.paligemma_with_expert.gemma_expert
        members = _groups(expert)
        if not members:
            raise ValueError(f"the action expert of {type(model).__name__} has none of the projection groups {GROUPS}")
        if scope == "all":  # the language model's Gemma groups and SigLIP's attention (GROUPS, by class)
            members = _groups(model.paligemma_with_expert.paligemma, LANGUAGE_MLP_MAX_ROWS) + members
        self.scope = scope
        self.groups = [ProjectionGroup(m, max_rows) for m, max_rows in members]
        self._views = [view for group in self.groups for view in group._views]  # one flat list: checked per replay

    def intact(self) -> bool:
        """Whether every group's Linears still hold views of its stack (host-side, no device sync)."""
        return all(module._parameters.get(name) is param and param.data_ptr() == start
                   for module, name, param, start in self._views)

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """Inside the block, the groups run as stacked GEMMs; the Linears are plain again on exit."""
        if not self.intact():
            raise RuntimeError("the action expert's projections were replaced since they were merged "
                               "(model.to(...) or new nn.Parameter objects): merge them again")
        swapped = []
        try:
            for group in self.groups:
                for index, linear in enumerate(group.members):
                    linear.__dict__[_GROUP] = group
                    linear.__class__ = _routed_linear(index)
                    swapped.append(linear)
            yield
        finally:
            for linear in swapped:
                linear.__class__ = nn.Linear
                linear.__dict__.pop(_GROUP, None)
            for group in self.groups:
                group._input, group._parts = None, ()

    def undo(self) -> None:
        """Every Linear's parameters in their own storage again."""
        for group in self.groups:
            group.undo()

    @property
    def nbytes(self) -> int:
        """Device memory of the stacks (the Linears' parameters are views of it: nothing is held twice)."""
        return sum(g.weight.numel() * g.weight.element_size()
                   + (g.bias.numel() * g.bias.element_size() if g.bias is not None else 0) for g in self.groups)

    def __repr__(self) -> str:
        sizes: dict[int, int] = {}
        for group in self.groups:
            sizes[len(group.members)] = sizes.get(len(group.members), 0) + 1
        listed = ", ".join(f"{count} of {size}" for size, count in sorted(sizes.items(), reverse=True))
        return f"MergedProjections({listed} Linears, scope={self.scope!r})"
