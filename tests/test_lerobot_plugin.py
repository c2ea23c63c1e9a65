"""The lerobot plugin ``lerobot_policy_geoscaffold``: discovery, ``make_policy``, its fields, checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_geoscaffold", reason="pip install -e plugins/lerobot_policy_geoscaffold")

from lerobot_plugin_fixtures import CAMERAS, chunk, load, pruned_length, save_tiny_checkpoint

from geoscaffold_kernels import keep_count
from geoscaffold_kernels.integrations.lerobot import enable_pruning

pytestmark = pytest.mark.lerobot

KINDS = ["pi05", "pi0"]
T = 256  # tokens per view (224 px, 14 px patches)
FULL = len(CAMERAS) * T + 32


@pytest.fixture(scope="module", params=KINDS)
def checkpoints(request, tmp_path_factory):
    """(stock checkpoint, the same wrapped at R = 0.8) of one kind."""
    from lerobot_policy_geoscaffold.checkpoint import wrap_checkpoint

    root = tmp_path_factory.mktemp(request.param)
    stock = save_tiny_checkpoint(root / "stock", request.param, seed=3)
    return stock, wrap_checkpoint(stock, root / "wrapped", ratio=0.8)


def test_found_by_lerobots_own_discovery_in_a_fresh_process():
    code = """
import json, sys
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.import_utils import register_third_party_plugins
before = set(PreTrainedConfig.get_known_choices())
register_third_party_plugins()
from lerobot.policies.factory import get_policy_class
after = set(PreTrainedConfig.get_known_choices())
ours = ("pi05_geoscaffold", "pi0_geoscaffold")
print(json.dumps({"before": sorted(before & set(ours)), "new": sorted(after - before),
                  "classes": [get_policy_class(t).__name__ for t in ours]}))
"""
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
        check=False,  # the assert below shows stderr
    )
    assert out.returncode == 0, out.stderr[-2000:]
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert found["before"] == []
    assert {"pi05_geoscaffold", "pi0_geoscaffold"} <= set(found["new"])
    assert found["classes"] == ["PI05GeoScaffoldPolicy", "PI0GeoScaffoldPolicy"]


def test_processors_are_lerobots():
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
    from lerobot_policy_geoscaffold import processor_geoscaffold as processors

    assert processors.make_pi05_geoscaffold_pre_post_processors is make_pi05_pre_post_processors
    assert processors.make_pi0_geoscaffold_pre_post_processors is make_pi0_pre_post_processors


def test_make_policy_builds_the_plugin_type_and_prunes(checkpoints):
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    stock, wrapped = checkpoints
    policy = load(wrapped)
    base = PI05Policy if policy.config.type == "pi05_geoscaffold" else PI0Policy
    assert isinstance(policy, base) and type(policy) is not base
    assert policy.config.type in ("pi05_geoscaffold", "pi0_geoscaffold")
    actions = chunk(policy)
    kept = pruned_length(len(CAMERAS), keep_count(T, 0.8))
    assert policy.pruning.last_lengths == [FULL, FULL, kept, kept]
    assert policy.pruning.last_indices.shape == (2, len(CAMERAS) * keep_count(T, 0.8))
    assert not torch.equal(actions, chunk(load(stock)))


def test_ratio_zero_is_the_stock_policy_exactly(checkpoints):
    stock, wrapped = checkpoints
    policy = load(wrapped, pruning_ratio=0.0)
    assert policy.pruning is None
    assert torch.equal(chunk(policy), chunk(load(stock)))


def test_cli_overrides_reach_the_policy(checkpoints):
    stock, wrapped = checkpoints
    policy = load(
        wrapped,
        pruning_ratio=0.9,
        pruning_method="fastv",
        pruning_layer=1,
        pruning_regions=(2, 2),
        pruning_rho=0.5,
    )
    config = policy.config
    assert (
        config.pruning_ratio,
        config.pruning_method,
        config.pruning_layer,
        config.pruning_regions,
        config.pruning_rho,
    ) == (0.9, "fastv", 1, (2, 2), 0.5)
    actions = chunk(policy)
    kept = pruned_length(len(CAMERAS), keep_count(T, 0.9))
    assert policy.pruning.last_lengths == [FULL, kept, kept, kept]
    reference = load(stock)
    with enable_pruning(reference, ratio=0.9, method="fastv", layer=1, regions=(2, 2), rho=0.5) as handle:
        assert torch.equal(chunk(reference), actions)
        assert torch.equal(handle.last_indices, policy.pruning.last_indices)

    by_keep = load(wrapped, pruning_ratio=0.0, pruning_keep=40, pruning_drop_padding=True)
    chunk(by_keep, masked=(1,))
    assert by_keep.pruning.last_indices.shape[-1] == 40  # drop_padding: the masked camera slot is not run
    assert by_keep.pruning.last_lengths[0] == T + 32


def test_save_and_reload_keep_the_pruning_fields(checkpoints, tmp_path):
    _, wrapped = checkpoints
    policy = load(wrapped, pruning_ratio=0.875, pruning_method="stride")
    actions = chunk(policy)
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert (saved["type"], saved["pruning_ratio"], saved["pruning_method"]) == (
        policy.config.type,
        0.875,
        "stride",
    )
    for name in ("model.safetensors",):
        assert (tmp_path / name).is_file()
    for name in os.listdir(wrapped):  # the processors travel separately in lerobot; link them for make_policy
        if not (tmp_path / name).exists():
            (tmp_path / name).symlink_to(Path(wrapped, name).resolve())
    reloaded = load(tmp_path)
    assert (reloaded.config.pruning_ratio, reloaded.config.pruning_method) == (0.875, "stride")
    assert torch.equal(chunk(reloaded), actions)


def test_compile_model_compiles_the_pruned_path(checkpoints):
    """lerobot's ``compile_model`` wraps ``sample_actions`` in its constructor; the pruned seam is what it
    traces (one graph, no break), since pruning is enabled before the first (tracing) call."""
    from lerobot_plugin_fixtures import observation

    _, wrapped = checkpoints
    policy = load(wrapped, compile_model=True)
    original = getattr(policy.model.sample_actions, "_torchdynamo_orig_callable", None)
    assert original is not None, "compile_model=True did not compile sample_actions"
    obs, noise = observation(policy)
    images, img_masks = policy._preprocess_images(obs)
    extra = {"state": policy.prepare_state(obs)} if policy.config.type == "pi0_geoscaffold" else {}
    lang = (obs["observation.language.tokens"], obs["observation.language.attention_mask"])
    explained = torch._dynamo.explain(original)(images, img_masks, *lang, **extra, noise=noise, num_steps=2)
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]
    kept = pruned_length(len(CAMERAS), keep_count(T, 0.8))
    assert policy.pruning.last_lengths[-1] == kept
    torch._dynamo.reset()


def test_block_tuning_compile_gets_the_inductor_fix_pruned_or_not(checkpoints):
    """The stock side of a comparison (pruning off) compiles with the same inductor fix as the pruned side."""
    from torch._inductor import config as inductor_config

    _, wrapped = checkpoints
    with inductor_config.patch({"triton.min_split_scan_rblock": 256}):
        policy = load(wrapped, pruning_ratio=0.0, compile_model=True, compile_mode="max-autotune")
        assert policy.pruning is None
        assert inductor_config.triton.min_split_scan_rblock == 1


def test_cuda_graph_fields_capture_the_whole_call(checkpoints, tmp_path):
    from geoscaffold_kernels.integrations.lerobot import WholeCallGraph

    _, wrapped = checkpoints
    plain = load(wrapped)
    assert plain.graphs is None and "sample_actions" not in plain.model.__dict__
    policy = load(wrapped, cuda_graph=True)
    assert isinstance(policy.graphs, WholeCallGraph) and policy.model.sample_actions is policy.graphs
    assert policy.graphs.blocks is None and policy.pruning is not None
    actions = chunk(policy)  # CPU tensors: the graph runs the call eagerly, pruned as configured
    assert policy.graphs.stats.last.startswith("eager: CUDA graphs need CUDA tensors")
    assert torch.equal(actions, chunk(plain))
    assert policy.pruning.last_lengths == plain.pruning.last_lengths
    with_blocks = load(wrapped, cuda_graph=True, cuda_graph_compile_blocks=True)
    assert with_blocks.graphs.blocks is not None and with_blocks.graphs.blocks.belongs_to(with_blocks.model)
    assert not with_blocks.graphs.blocks.layers
    with_layers = load(wrapped, cuda_graph=True, cuda_graph_compile_blocks=True, cuda_graph_compile_layers=True)
    assert with_layers.graphs.blocks.layers and with_layers.graphs.blocks.belongs_to(with_layers.model)
    assert not policy.graphs.encode_images_together and not with_blocks.graphs.encode_images_together
    together = load(wrapped, cuda_graph=True, cuda_graph_images_together=True)
    assert together.graphs.encode_images_together and together.graphs.blocks is None
    assert not policy.graphs.merge_projections and not together.graphs.merge_projections
    merged = load(wrapped, cuda_graph=True, cuda_graph_merge_projections=True)
    assert merged.graphs.merge_projections == "expert" and merged.graphs.projections is None  # at the first capture
    merged_all = load(wrapped, cuda_graph=True, cuda_graph_merge_projections="all")
    assert merged_all.graphs.merge_projections == "all"
    policy.save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["cuda_graph"] is True


def test_config_errors_name_the_field():
    from lerobot_policy_geoscaffold import PI0GeoScaffoldConfig, PI05GeoScaffoldConfig

    for config_cls in (PI05GeoScaffoldConfig, PI0GeoScaffoldConfig):
        with pytest.raises(ValueError, match="pruning_ratio"):
            config_cls(pruning_ratio=1.0)
        with pytest.raises(ValueError, match="pruning_method"):
            config_cls(pruning_method="nope")
        with pytest.raises(ValueError, match="pruning_rho"):
            config_cls(pruning_rho=0.0)
        with pytest.raises(ValueError, match="pruning_ratio or pruning_keep"):
            config_cls(pruning_ratio=0.5, pruning_keep=10)
        with pytest.raises(TypeError, match="pruning_keep"):
            config_cls(pruning_keep=1.5)
        with pytest.raises(ValueError, match="pruning_layer"):
            config_cls(pruning_layer=0)
        with pytest.raises(TypeError, match="pruning_regions"):
            config_cls(pruning_regions=(4,))
        with pytest.raises(TypeError, match="pruning_regions"):
            config_cls(pruning_regions=4)
        with pytest.raises(TypeError, match="cuda_graph"):
            config_cls(cuda_graph="yes")
        with pytest.raises(ValueError, match="cuda_graph_compile_blocks needs cuda_graph"):
            config_cls(cuda_graph_compile_blocks=True)
        with pytest.raises(ValueError, match="cuda_graph_compile_layers needs cuda_graph_compile_blocks"):
            config_cls(cuda_graph=True, cuda_graph_compile_layers=True)
        with pytest.raises(TypeError, match="cuda_graph_compile_layers"):
            config_cls(cuda_graph=True, cuda_graph_compile_blocks=True, cuda_graph_compile_layers=1)
        with pytest.raises(ValueError, match="cuda_graph_images_together needs cuda_graph"):
            config_cls(cuda_graph_images_together=True)
        with pytest.raises(TypeError, match="cuda_graph_images_together"):
            config_cls(cuda_graph=True, cuda_graph_images_together=1)
        with pytest.raises(ValueError, match="cuda_graph_merge_projections needs cuda_graph"):
            config_cls(cuda_graph_merge_projections=True)
        with pytest.raises(ValueError, match="cuda_graph_merge_projections"):
            config_cls(cuda_graph=True, cuda_graph_merge_projections="yes")
        with pytest.raises(TypeError, match="cuda_graph_merge_projections"):
            config_cls(cuda_graph=True, cuda_graph_merge_projections=1)
        with pytest.raises(ValueError, match="cuda_graph or compile_model"):
            config_cls(cuda_graph=True, compile_model=True)
        assert not config_cls().pruning_enabled
        assert config_cls(pruning_drop_padding=True).pruning_enabled


def test_model_dependent_range_errors_come_at_construction(checkpoints):
    _, wrapped = checkpoints
    with pytest.raises(ValueError, match="layer"):
        load(wrapped, pruning_layer=4)  # the tiny backbone has 4 layers: K must be 1..3
