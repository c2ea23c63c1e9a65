"""``torch.ops.geoscaffold.select``: the custom-op registration (schema, device kernels, fake).

The configuration is flattened into plain ints/floats/strings so the schema never changes. The op is
opaque to ``torch.compile`` (no graph break around it) and its fake implementation gives the static
output shape ``[B, num_views*keep]`` from the arguments alone.
"""

from __future__ import annotations

import torch

from .backend import choose_backend
from .torch_path import select_torch
from .validation import check_op_args, under_dispatch_mode_or_transform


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
    if torch.compiler.is_compiling() or under_dispatch_mode_or_transform():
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
    Every argument is checked as ``select`` checks it (same messages; shapes and values only, no host
    sync, so the fake checks them too); ``select`` additionally checks NaN/Inf.
    """
    check_op_args(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                  regions_w, rho, backend)
    return _run(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                regions_w, rho, backend)


@select_op.register_fake
def _select_fake(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                 regions_w, rho, backend):
    check_op_args(attn, query_mask, random_keys, keep, grid_h, grid_w, num_views, method, regions_h,
                  regions_w, rho, backend)  # so that a torch.compile trace raises what eager raises
    return attn.new_empty((attn.shape[0], num_views * keep), dtype=torch.long)


@select_op.register_vmap
def _select_vmap(info, in_dims, attn, query_mask, random_keys, *config):
    """``torch.vmap`` over the op: the mapped axis joins the batch axis (samples are independent).

    attn: [N, B, ...] (any mapped axis) -> [N*B, ...]; unmapped query_mask / random_keys are repeated.
    """
    n = info.batch_size

    def fold(x: torch.Tensor | None, dim: int | None) -> torch.Tensor | None:
        if x is None:
            return None
        x = x.movedim(dim, 0) if dim is not None else x.expand(n, *x.shape)
        return x.reshape(n * x.shape[1], *x.shape[2:])

    attn_dim, mask_dim, keys_dim = in_dims[:3]
    out = select_op(fold(attn, attn_dim), fold(query_mask, mask_dim), fold(random_keys, keys_dim), *config)
    return out.reshape(n, -1, out.shape[-1]), 0
