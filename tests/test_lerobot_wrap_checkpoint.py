"""``geoscaffold wrap-checkpoint`` / ``wrap_checkpoint``: config kept, weights linked, bad input named."""

from __future__ import annotations

import json
import os

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_geoscaffold", reason="pip install -e plugins/lerobot_policy_geoscaffold")

from lerobot_plugin_fixtures import save_tiny_checkpoint

from geoscaffold_kernels.cli import main

pytestmark = pytest.mark.lerobot

PRUNING = (
    "pruning_ratio",
    "pruning_keep",
    "pruning_layer",
    "pruning_method",
    "pruning_regions",
    "pruning_rho",
    "pruning_drop_padding",
)
GRAPH = ("cuda_graph", "cuda_graph_compile_blocks", "cuda_graph_images_together", "cuda_graph_merge_projections",
         "cuda_graph_compile_layers")


@pytest.fixture(scope="module")
def stock(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("wrap") / "stock", "pi0", seed=7)


def _config(folder):
    return json.loads((folder / "config.json").read_text())


def test_every_field_kept_and_nothing_copied(stock, tmp_path):
    dst = tmp_path / "gs"
    assert (
        main(
            [
                "wrap-checkpoint",
                str(stock),
                str(dst),
                "--ratio",
                "0.875",
                "--method",
                "fastv",
                "--regions",
                "2x4",
                "--drop-padding",
            ]
        )
        == 0
    )
    source, wrapped = _config(stock), _config(dst)
    assert wrapped["type"] == "pi0_geoscaffold"
    assert {k: v for k, v in wrapped.items() if k != "type" and k not in PRUNING + GRAPH} == {
        k: v for k, v in source.items() if k != "type"
    }
    assert [wrapped[k] for k in PRUNING] == [0.875, None, 2, "fastv", [2, 4], 0.2, True]
    assert [wrapped[k] for k in GRAPH] == [False, False, False, False, False]
    entries = sorted(os.listdir(dst))
    assert entries == sorted(os.listdir(stock))
    for name in entries:
        if name != "config.json":
            assert (dst / name).is_symlink() and (dst / name).resolve() == (stock / name).resolve()

    # lerobot reads the fields back as its config (what --policy.path does)
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(str(dst), local_files_only=True)
    assert (config.type, config.pruning_ratio, config.pruning_regions, config.pruning_drop_padding) == (
        "pi0_geoscaffold",
        0.875,
        (2, 4),
        True,
    )
    assert (
        config.chunk_size == source["chunk_size"]
        and config.tokenizer_max_length == source["tokenizer_max_length"]
    )


def test_rewrap_keeps_unnamed_fields_and_hardlinks(stock, tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    assert main(["wrap-checkpoint", str(stock), str(first), "--ratio", "0.8", "--method", "stride"]) == 0
    assert main(["wrap-checkpoint", str(first), str(second), "--ratio", "0.9", "--hardlink"]) == 0
    config = _config(second)
    assert (config["type"], config["pruning_ratio"], config["pruning_method"]) == (
        "pi0_geoscaffold",
        0.9,
        "stride",
    )
    weights = second / "model.safetensors"
    assert not weights.is_symlink() and os.stat(weights).st_ino == os.stat(stock / "model.safetensors").st_ino
    # --keep replaces a wrapped SRC's ratio
    assert main(["wrap-checkpoint", str(first), str(second), "--keep", "30", "--force"]) == 0
    assert (_config(second)["pruning_ratio"], _config(second)["pruning_keep"]) == (0.0, 30)


def test_the_whole_call_graph_fields_reach_a_served_checkpoint(stock, tmp_path, capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    assert main(["wrap-checkpoint", str(stock), str(first), "--ratio", "0.8", "--cuda-graph", "--compile-blocks",
                 "--compile-layers", "--images-together", "--merge-projections"]) == 0
    assert ("whole-call CUDA graph with compiled blocks and layers, images encoded together, projections merged"
            in capsys.readouterr().out)
    assert [_config(first)[k] for k in GRAPH] == [True, True, True, True, True]
    from lerobot.configs.policies import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(str(first), local_files_only=True)
    assert [getattr(config, k) for k in GRAPH] == [True, True, True, True, True]
    assert main(["wrap-checkpoint", str(first), str(second), "--ratio", "0.9"]) == 0  # a rewrap keeps them
    assert [_config(second)[k] for k in GRAPH] == [True, True, True, True, True]
    assert main(["wrap-checkpoint", str(first), str(second), "--no-cuda-graph", "--no-compile-blocks",
                 "--no-compile-layers", "--no-images-together", "--no-merge-projections", "--force"]) == 0
    assert [_config(second)[k] for k in GRAPH] == [False, False, False, False, False]
    assert main(["wrap-checkpoint", str(first), str(second), "--cuda-graph", "--merge-all-projections",
                 "--force"]) == 0
    assert _config(second)["cuda_graph_merge_projections"] == "all" and "merged (all)" in capsys.readouterr().out
    assert PreTrainedConfig.from_pretrained(str(second), local_files_only=True).cuda_graph_merge_projections == "all"
    assert main(["wrap-checkpoint", str(stock), str(tmp_path / "y"), "--merge-projections"]) == 2
    assert "cuda_graph_merge_projections needs cuda_graph" in capsys.readouterr().err
    assert main(["wrap-checkpoint", str(stock), str(tmp_path / "z"), "--images-together"]) == 2
    assert "cuda_graph_images_together needs cuda_graph" in capsys.readouterr().err
    assert main(["wrap-checkpoint", str(stock), str(tmp_path / "x"), "--compile-blocks"]) == 2
    assert "cuda_graph_compile_blocks needs cuda_graph" in capsys.readouterr().err
    assert main(["wrap-checkpoint", str(stock), str(tmp_path / "w"), "--cuda-graph", "--compile-layers"]) == 2
    assert "cuda_graph_compile_layers needs cuda_graph_compile_blocks" in capsys.readouterr().err
    compiled = tmp_path / "compiled"
    compiled.mkdir()
    (compiled / "config.json").write_text(json.dumps({**_config(stock), "compile_model": True}))
    assert main(["wrap-checkpoint", str(compiled), str(tmp_path / "y"), "--cuda-graph"]) == 2
    assert "cuda_graph or compile_model" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--ratio", "1.5"], "out of range"),
        (["--method", "nope"], "invalid choice"),
        (["--rho", "0"], "pruning_rho"),
        (["--layer", "0"], "pruning_layer"),
    ],
)
def test_bad_pruning_arguments_are_named(stock, tmp_path, capsys, extra, message):
    assert main(["wrap-checkpoint", str(stock), str(tmp_path / "x"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_refuses_to_overwrite_or_wrap_what_it_should_not(stock, tmp_path, capsys):
    assert main(["wrap-checkpoint", str(stock), str(stock)]) == 2
    assert "DST must differ from SRC" in capsys.readouterr().err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["wrap-checkpoint", str(stock), str(busy)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["wrap-checkpoint", str(stock), str(busy), "--force"]) == 2  # not ours: never cleared
    assert "not a wrapped checkpoint" in capsys.readouterr().err
    assert (busy / "notes.txt").read_text() == "mine"
    other = tmp_path / "act"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"type": "act"}))
    assert main(["wrap-checkpoint", str(other), str(tmp_path / "y")]) == 2
    assert "takes pi05 or pi0 checkpoints" in capsys.readouterr().err
    assert main(["wrap-checkpoint", str(tmp_path / "missing"), str(tmp_path / "z")]) == 2
    assert "no config.json" in capsys.readouterr().err
