"""Tiny lerobot checkpoint folders for the plugin tests, made offline.

A checkpoint is what ``save_pretrained`` writes for a trained policy: ``config.json``, ``model.safetensors``
and lerobot's own processor pipelines with their normalization stats. Two things differ from a real one,
both because nothing may be downloaded here:

- the weights are a tiny random pi0.5 / pi0 (``build.py``'s "tiny" size), which lerobot can only rebuild
  inside ``lerobot_architecture("tiny")`` (lerobot hard-codes the Gemma sizes); in a subprocess that is
  ``tests/tiny_lerobot.py``;
- the tokenizer step points at a local word-level tokenizer instead of PaliGemma's (ids < the tiny vocab).

The cameras and state are LIBERO's (``observation.images.image`` / ``image2``, an 8-dim state, 7-dim
actions), so the same checkpoint runs under the test env plugin
(``tests/plugins/lerobot_env_geoscaffold_test``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

CAMERAS = ("image", "image2")
STATE_DIM = 8
ACTION_DIM = 7
MAX_LENGTH = 32  # tokenizer_max_length of the tiny checkpoints: short prompts keep the prefix small
NUM_STEPS = 3  # num_inference_steps of the tiny checkpoints (lerobot's 10 would triple every test's time)
WORDS = (
    "task",
    "state",
    "action",
    "pick",
    "up",
    "the",
    "cube",
    "put",
    "it",
    "in",
    "basket",
    "push",
    ",",
    ";",
    ":",
)


def save_tokenizer(folder: Path) -> Path:
    """A word-level fast tokenizer (ids 0..~270) saved where ``AutoTokenizer.from_pretrained`` finds it."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<unk>": 1, "<bos>": 2, "<eos>": 3}
    for word in (*WORDS, *map(str, range(256))):
        vocab.setdefault(word, len(vocab))
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()]
    )
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>"
    )
    tokenizer.save_pretrained(folder)
    return folder


def _features() -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        f"observation.images.{name}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
        for name in CAMERAS
    }
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return inputs, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}


def _stats() -> dict[str, dict[str, torch.Tensor]]:
    def stats(dim: int) -> dict[str, torch.Tensor]:
        return {
            "mean": torch.zeros(dim),
            "std": torch.ones(dim),
            "min": -torch.ones(dim),
            "max": torch.ones(dim),
            "q01": -torch.ones(dim),
            "q99": torch.ones(dim),
            "q10": -0.8 * torch.ones(dim),
            "q90": 0.8 * torch.ones(dim),
        }

    return {"observation.state": stats(STATE_DIM), "action": stats(ACTION_DIM)}


def save_tiny_checkpoint(folder: Path, kind: str = "pi05", seed: int = 0, **config: Any) -> Path:
    """Save a tiny random ``pi05`` / ``pi0`` checkpoint (policy + lerobot's processors) into ``folder``."""
    from lerobot.policies.pi0 import processor_pi0
    from lerobot.policies.pi05 import processor_pi05
    from lerobot.processor import TokenizerProcessorStep

    from geoscaffold_kernels.lerobot_tools.build import build_pi0, build_pi05

    tokenizer_dir = save_tokenizer(folder / "tokenizer")
    inputs, outputs = _features()
    build = build_pi05 if kind == "pi05" else build_pi0
    policy = build(
        "tiny",
        seed=seed,
        num_cameras=len(CAMERAS),
        input_features=inputs,
        output_features=outputs,
        tokenizer_max_length=MAX_LENGTH,
        **{"num_inference_steps": NUM_STEPS, **config},
    )
    module = processor_pi05 if kind == "pi05" else processor_pi0

    def local_tokenizer(**kwargs: Any) -> Any:
        return TokenizerProcessorStep(**{**kwargs, "tokenizer_name": str(tokenizer_dir)})

    original = module.TokenizerProcessorStep
    module.TokenizerProcessorStep = local_tokenizer  # lerobot names PaliGemma's tokenizer, a download
    try:
        make = module.make_pi05_pre_post_processors if kind == "pi05" else module.make_pi0_pre_post_processors
        preprocessor, postprocessor = make(policy.config, dataset_stats=_stats())
    finally:
        module.TokenizerProcessorStep = original
    policy.save_pretrained(folder)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    return folder


def load(path: Path, **cli_overrides: Any) -> Any:
    """``make_policy`` of a checkpoint folder as lerobot-eval does it (``--policy.path=`` + overrides)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy

    from geoscaffold_kernels.lerobot_tools.build import lerobot_architecture

    overrides = [f"--{k}={_cli(v)}" for k, v in cli_overrides.items()]
    config = PreTrainedConfig.from_pretrained(str(path), cli_overrides=overrides, local_files_only=True)
    config.pretrained_path = Path(path)
    with lerobot_architecture("tiny"):
        policy = make_policy(config, ds_meta=_Meta())
    return policy.eval()


def _cli(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ",".join(map(str, value)) + "]"
    return str(value)


class _Meta:
    """The smallest dataset metadata ``make_policy`` accepts (features only, no stats)."""

    def __init__(self) -> None:
        inputs, outputs = _features()
        self.features = {
            key: {
                "dtype": "image" if ft.type.name == "VISUAL" else "float32",
                "shape": (224, 224, 3) if ft.type.name == "VISUAL" else ft.shape,
                "names": ["height", "width", "channels"] if ft.type.name == "VISUAL" else None,
            }
            for key, ft in {**inputs, **outputs}.items()
        }

    def __bool__(self) -> bool:
        return True


def observation(
    policy: Any, seed: int = 0, batch_size: int = 2, masked: tuple[int, ...] = ()
) -> tuple[dict[str, Any], torch.Tensor]:
    """A lerobot batch for ``predict_action_chunk`` (two prompts of different lengths) and its noise;
    the camera slots in ``masked`` are missing from it (lerobot then feeds a masked slot)."""
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    batch = make_batch(
        policy,
        batch_size,
        masked_cameras=masked,
        prompt_lengths=(7, 15)[:batch_size],
        seed=seed,
        max_length=MAX_LENGTH,
    )
    return batch["observation"], batch["noise"]


def chunk(policy: Any, seed: int = 0, masked: tuple[int, ...] = (), **kwargs: Any) -> torch.Tensor:
    """``predict_action_chunk`` with fixed noise: ``[B, chunk, ACTION_DIM]``."""
    obs, noise = observation(policy, seed, masked=masked)
    return policy.predict_action_chunk(obs, noise=noise, **kwargs)


def pruned_length(views: int, keep: int, text: int = MAX_LENGTH, multiple: int = 8) -> int:
    """Prefix length of the layers from K on: kept visual tokens + text, rounded up to ``multiple``."""
    return -(-(views * keep + text) // multiple) * multiple


def hide_plugin_logs() -> None:
    """lerobot prints banners and key notes while loading; keep test output readable."""
    import logging

    logging.getLogger().setLevel(logging.ERROR)
