"""``torch.ops.geoscaffold.select``: the custom-op registration (schema, device kernels, fake).

The configuration is flattened into plain ints/floats/strings so the schema never changes. The op is
opaque to ``torch.compile`` (no graph break around it) and its fake implementation gives the static
output shape ``[B, num_views*keep]`` from the arguments alone.
"""

from __future__ import annotations

import torch

from .backend import choose_backend
from .torch_path import select_torch


def _run(
    attn: torch.Tensor,
    query_mask: torch.Tensor | None,
    random_keys: torch.Tensor | None,
    keep: int,
    grid_h: int,
    grid_w: int,
    num_views: int,
    method: str,
    regions_h: int,
    regions_w: int,
    rho: float,
    backend: str,
) -> torch.Tensor:
    grid, regions = (grid_h, grid_w), (regions_h, regions_w)
    if backend == "auto":  # the op called directly: ``select`` hands over its decision instead
        backend = choose_backend(attn, method=method, grid=grid, regions=regions, backend=backend)
    if backend == "triton":
        from .launch import select_triton  # lazy: the torch path needs no triton

        return select_triton(attn, query_mask, keep=keep, grid=grid, num_views=num_views, method=method,
                             regions=regions, rho=rho)
    return select_torch(attn, query_mask, random_keys, keep=keep, grid=grid, num_views=num_views,
                        method=method, regions=regions, rho=rho)


def dispatcher_can_be_skipped(*tensors: torch.Tensor | None) -> bool:
    """Whether calling ``_run`` directly is indistinguishable from calling the op (saves ~30 us of host time).

    True only for plain tensors in eager mode: not while ``torch.compile`` traces, not under a Python
    dispatch mode (FakeTensorMode, ...) or a functorch transform, where the op and its fake must be seen.
    """
    if torch.compiler.is_compiling():
        return False
    try:
        from torch.utils._python_dispatch import _get_current_dispatch_mode

        if _get_current_dispatch_mode() is not None or torch._C._functorch.peek_interpreter_stack() is not None:
            return False
    except (ImportError, AttributeError):  # private hooks moved: always take the op
        return False
    return all(t is None or type(t) is torch.Tensor for t in tensors)


@torch.library.custom_op("geoscaffold::select", mutates_args=())
def select_op(
    attn: torch.Tensor,
    query_mask: torch.Tensor | None,
    random_keys: torch.Tensor | None,
    keep: int,
    grid_h: int,
    grid_w: int,
    num_views: int,
    method: str,
    regions_h: int,
    regions_w: int,
    rho: float,
    backend: str,
) -> torch.Tensor:
    """Kept visual-token indices [B, num_views*keep] int64. Arguments as in ``geoscaffold_kernels.select``.

    ``backend``: "triton" runs the fused kernel (on CPU tensors in Triton's interpreter, with
    ``TRITON_INTERPRET=1``), "torch" the vectorized PyTorch path, "auto" lets ``backend.choose_backend``
    decide. ``select`` passes its own decision ("triton" only where ``choose_backend`` allowed it), so the
    op does not decide a second time.
    """
    return _run(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                regions_w, rho, backend)


@select_op.register_fake
def _select_fake(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                 regions_w, rho, backend):
    return attn.new_empty((attn.shape[0], num_views * keep), dtype=torch.long)
