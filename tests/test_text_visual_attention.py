"""``torch.ops.geoscaffold.text_visual_attention`` against transformers' materialized eager attention."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("lerobot")
transformers_gemma = pytest.importorskip("transformers.models.gemma.modeling_gemma")

import geoscaffold_kernels.text_visual_attention  # noqa: F401  (registers the op)

pytestmark = pytest.mark.lerobot

op = torch.ops.geoscaffold.text_visual_attention


class _Module(torch.nn.Module):
    """What ``eager_attention_forward`` reads from the attention module."""

    def __init__(self, groups: int) -> None:
        super().__init__()
        self.num_key_value_groups = groups
        self.eval()


def _case(batch, heads, kv_heads, num_q, num_k, dim, dtype, seed=0, padded=True):
    g = torch.Generator().manual_seed(seed)
    query = torch.randn(batch, heads, num_q, dim, generator=g).to(dtype)
    key = torch.randn(batch, kv_heads, num_k, dim, generator=g).to(dtype)
    valid = torch.ones(batch, num_k, dtype=torch.bool)
    if padded:  # a padded tail of keys per sample, and one fully masked query row (a padding query)
        for b in range(batch):
            valid[b, num_k - 3 * (b + 1):] = False
    mask = torch.where(valid[:, None, None, :], 0.0, -2.3819763e38).expand(batch, 1, num_q, num_k).clone()
    if padded:
        mask[:, :, -1, :] = -2.3819763e38
    return query, key, mask


def _eager(query, key, mask, scaling):
    value = torch.zeros_like(key)
    groups = query.shape[1] // key.shape[1]
    _, weights = transformers_gemma.eager_attention_forward(_Module(groups), query, key, value, mask, scaling)
    return weights


@pytest.mark.parametrize(("batch", "heads", "kv_heads", "num_q", "num_k", "dim", "start", "length"), [
    pytest.param(2, 8, 1, 13, 97, 16, 0, 64, id="B2-H8-Hkv1-Tq13-S97-vis0:64"),
    pytest.param(1, 4, 2, 1, 50, 8, 10, 30, id="B1-H4-Hkv2-Tq1-S50-vis10:40"),
    pytest.param(3, 2, 2, 7, 33, 32, 0, 33, id="B3-H2-Hkv2-Tq7-S33-all"),
])
@pytest.mark.parametrize("average", [False, True], ids=["per-head", "mean"])
def test_matches_eager_weights_float32(batch, heads, kv_heads, num_q, num_k, dim, start, length, average):
    query, key, mask = _case(batch, heads, kv_heads, num_q, num_k, dim, torch.float32)
    scaling = dim**-0.5
    got = op(query, key, mask, scaling, start, length, average)
    want = _eager(query, key, mask, scaling)[..., start:start + length]
    want = want.mean(dim=1) if average else want
    assert got.dtype == torch.float32 and got.shape == want.shape
    torch.testing.assert_close(got, want, atol=1e-7, rtol=1e-6)


def test_matches_eager_weights_bfloat16():
    query, key, mask = _case(2, 8, 1, 11, 70, 16, torch.bfloat16)
    got = op(query, key, mask, 0.25, 0, 48, False)
    want = _eager(query, key, mask, 0.25)[..., :48].float()  # eager rounds its probabilities to bf16
    torch.testing.assert_close(got, want, atol=4e-3, rtol=1e-2)


def test_rows_need_not_sum_to_one_and_no_mask():
    query, key, _ = _case(1, 2, 1, 5, 40, 8, torch.float32, padded=False)
    got = op(query, key, None, 0.5, 0, 20, True)
    full = op(query, key, None, 0.5, 0, 40, True)
    torch.testing.assert_close(full.sum(-1), torch.ones(1, 5))
    assert bool((got.sum(-1) < 1).all())
    torch.testing.assert_close(got, full[..., :20])


def test_opcheck():
    query, key, mask = _case(2, 4, 1, 6, 30, 8, torch.float32)
    torch.library.opcheck(op, (query, key, mask, 0.3, 4, 20, True))
    torch.library.opcheck(op, (query, key, None, 0.3, 0, 30, False))


def test_compiles_fullgraph():
    query, key, mask = _case(2, 4, 1, 6, 30, 8, torch.float32)
    fn = torch.compile(lambda q, k, m: op(q, k, m, 0.3, 0, 16, True), fullgraph=True, backend="eager")
    torch.testing.assert_close(fn(query, key, mask), op(query, key, mask, 0.3, 0, 16, True))


def test_bad_arguments():
    query, key, mask = _case(1, 4, 1, 3, 20, 8, torch.float32)
    with pytest.raises(ValueError, match="key_start"):
        op(query, key, mask, 0.3, 10, 11, True)
    with pytest.raises(ValueError, match="multiple of Hkv"):
        op(query, key.expand(1, 3, 20, 8), None, 0.3, 0, 5, True)
    with pytest.raises(ValueError, match="4-D"):
        op(query[0], key, None, 0.3, 0, 5, True)
