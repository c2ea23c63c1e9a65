"""Real-time chunking (RTC) through the plugin: ``predict_action_chunk(..., inference_delay=,
prev_chunk_left_over=)`` with lerobot's RTC guidance (grad enabled inside each guided denoise step)."""

from __future__ import annotations

import contextlib
import io

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_geoscaffold", reason="pip install -e plugins/lerobot_policy_geoscaffold")

from lerobot_fixtures import masked_from_layer, pruned_mask
from lerobot_plugin_fixtures import CAMERAS, MAX_LENGTH, chunk, load, save_tiny_checkpoint

pytestmark = pytest.mark.lerobot

T = 256


@pytest.fixture(scope="module", params=["pi05", "pi0"])
def wrapped(request, tmp_path_factory):
    from lerobot_policy_geoscaffold.checkpoint import wrap_checkpoint

    root = tmp_path_factory.mktemp(f"rtc_{request.param}")
    return wrap_checkpoint(save_tiny_checkpoint(root / "stock", request.param, seed=5), root / "wrapped")


def with_rtc(policy):
    """RTC switched on the way lerobot-rollout does it (config + ``init_rtc_processor``)."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    policy.config.rtc_config = RTCConfig(enabled=True, execution_horizon=4)
    policy.init_rtc_processor()
    return policy


def rtc_chunk(policy):
    prev = torch.randn(2, 6, 7, generator=torch.Generator().manual_seed(9))  # left over of the last chunk
    with contextlib.redirect_stdout(io.StringIO()):
        return chunk(policy, seed=1, inference_delay=2, prev_chunk_left_over=prev)


def test_rtc_at_ratio_zero_is_stock_rtc_exactly(wrapped):
    stock = with_rtc(load(wrapped, pruning_ratio=0.0))
    assert stock.pruning is None
    reference = rtc_chunk(with_rtc(load(wrapped.parent / "stock")))
    assert torch.equal(rtc_chunk(stock), reference)
    keep_all = with_rtc(
        load(wrapped, pruning_ratio=0.0, pruning_keep=T)
    )  # the pruned path, keeping every token
    torch.testing.assert_close(rtc_chunk(keep_all), reference, atol=1e-5, rtol=0)
    assert keep_all.pruning.last_lengths[-1] >= len(CAMERAS) * T + MAX_LENGTH


def test_rtc_pruned_at_0_8_equals_the_masked_reference(wrapped):
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    policy = with_rtc(load(wrapped, pruning_ratio=0.8))
    assert supports_rtc_inference(policy)  # lerobot-rollout's gate for --inference.type=rtc
    actions = rtc_chunk(policy)
    lengths = policy.pruning.last_lengths
    assert lengths[-1] < lengths[0]  # the prefix really is shorter from layer K on
    reference = with_rtc(load(wrapped.parent / "stock"))
    pruned = pruned_mask(reference, policy.pruning.last_indices, lengths[0], views=len(CAMERAS))
    with masked_from_layer(reference, policy.config.pruning_layer, pruned):
        expected = rtc_chunk(reference)
    torch.testing.assert_close(actions, expected, atol=1e-4, rtol=0)
    assert not torch.equal(actions, rtc_chunk(reference))
