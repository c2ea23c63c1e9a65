"""Loading a local pi0 / pi0.5 checkpoint for the CLI, reading camera image files, tokenizing a prompt offline,
and reading the anchor-layer text -> visual attention of a checkpoint on given camera images.

Checkpoints saved from the reduced random-weight sizes of ``lerobot_tools.build`` (tiny, small) are
recognized from their weights' widths, so they reload with the right architecture.
"""

from __future__ import annotations

import importlib
import types
from pathlib import Path
from typing import Any

from geoscaffold_kernels.cli._common import CLIError

_EMBED_KEY = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"


def integration() -> Any:
    """What the CLI needs of lerobot: ``enable_pruning`` (the integration) and the ``build`` / ``inputs``
    modules of ``geoscaffold_kernels.lerobot_tools``."""
    try:
        import lerobot  # noqa: F401
    except ImportError:
        raise CLIError("this needs lerobot: pip install 'geoscaffold-kernels[lerobot]'") from None
    integ = importlib.import_module("geoscaffold_kernels.integrations.lerobot")
    tools = {sub: importlib.import_module(f"geoscaffold_kernels.lerobot_tools.{sub}") for sub in ("build", "inputs")}
    return types.SimpleNamespace(enable_pruning=integ.enable_pruning, **tools)


def checkpoint_size(path: Path) -> str:
    """ "tiny" / "small" for checkpoints of the reduced sizes (by the text width), else "full"."""
    integ = integration()
    try:
        from safetensors import safe_open

        files = sorted(path.glob("*.safetensors"))
        width = None
        for f in files:
            with safe_open(str(f), "pt") as st:
                if _EMBED_KEY in st.keys():  # noqa: SIM118 - safe_open has keys() but no __contains__
                    width = st.get_slice(_EMBED_KEY).get_shape()[-1]
                    break
    except Exception as e:  # noqa: BLE001 - a broken weights file
        raise CLIError(
            f"cannot read the weights of {path}: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
        ) from None
    archs = getattr(integ.build, "_ARCHS", {})
    for name, arch in archs.items():
        if width == arch.vlm.width:
            return name
    return "full"


def load_checkpoint(path: Path, *, device: str, dtype: str) -> tuple[Any, str]:
    """(policy on ``device`` in eval mode, size name)."""
    import torch

    integ = integration()
    size = checkpoint_size(path)
    import contextlib
    import io
    import logging

    root = logging.getLogger()
    level = root.level
    try:  # lerobot prints banners and key-matching notes while loading: keep the CLI's output readable
        root.setLevel(logging.ERROR)
        with contextlib.redirect_stdout(io.StringIO()):
            policy = integ.build.load_policy(path, size=size)
    except (OSError, ValueError, KeyError, RuntimeError, TypeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CLIError(f"cannot load {path} as a pi0 / pi0.5 checkpoint: {first}") from None
    finally:
        root.setLevel(level)
    policy = policy.to(device=torch.device(device))
    if dtype == "bfloat16":
        policy.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    elif dtype == "float32":
        policy = policy.float()
    return policy.eval(), size


def tokenize(path: Path, task: str, *, max_length: int, vocab: int, size: str):
    """``(tokens [1, L] int64, mask [1, L] bool)`` for the prompt, with the PaliGemma tokenizer found offline
    (in the checkpoint folder or the Hugging Face cache). Checkpoints of the reduced random-weight sizes
    have no tokenizer of their own: their prompt is hashed into their vocabulary instead."""
    import torch

    text = task.strip().replace("_", " ") + "\n"
    tok = None
    try:
        from transformers import AutoTokenizer

        for src in (str(path), "google/paligemma-3b-pt-224"):
            try:
                tok = AutoTokenizer.from_pretrained(src, local_files_only=True)
                break
            except Exception:  # noqa: BLE001, S112 - not available offline from this source
                continue
    except ImportError:
        tok = None
    if tok is not None:
        enc = tok(text, max_length=max_length, padding="max_length", truncation=True, return_tensors="pt")
        ids, mask = enc["input_ids"].long(), enc["attention_mask"].to(torch.bool)
        if int(ids.max()) < vocab:
            return ids, mask
    if size == "full":
        raise CLIError(
            "no PaliGemma tokenizer found offline (neither in the checkpoint folder nor in the "
            "Hugging Face cache as google/paligemma-3b-pt-224): cannot tokenize --task"
        )
    import zlib

    words = text.split()[:max_length]
    ids = torch.zeros(1, max_length, dtype=torch.long)
    mask = torch.zeros(1, max_length, dtype=torch.bool)
    for i, w in enumerate(words):
        ids[0, i] = 1 + zlib.crc32(w.encode()) % (vocab - 1)
        mask[0, i] = True
    return ids, mask


def policy_inputs(policy, images, *, task: str, path: Path, size: str, seed: int = 0) -> dict:
    """``make_batch`` for ``policy`` with the given camera images (``[1, 3, H, W]`` in [0, 1], one per
    slot from the first; slots beyond them are masked) and the tokenized ``task``."""

    integ = integration()
    cfg = policy.config
    slots = len(cfg.image_features)
    if len(images) > slots:
        raise CLIError(f"{len(images)} images given but the checkpoint has {slots} camera slot(s)")
    device = next(policy.parameters()).device
    masked = list(range(len(images), slots))
    batch = integ.inputs.make_batch(policy, 1, masked_cameras=masked, seed=seed)
    mi = batch["model_inputs"]
    for v, img in enumerate(images):
        mi["images"][v] = img.to(device) * 2 - 1
    vocab = policy.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.num_embeddings
    tokens, mask = tokenize(path, task, max_length=cfg.tokenizer_max_length, vocab=vocab, size=size)
    key_t, key_m = ("lang_tokens", "lang_masks") if "lang_tokens" in mi else ("tokens", "masks")
    mi[key_t], mi[key_m] = tokens.to(device), mask.to(device)
    return mi


def read_images(paths: list[Path]) -> list:
    """The files as RGB PIL images; a file PIL cannot read raises ``CLIError`` naming it."""
    from PIL import Image, UnidentifiedImageError

    images = []
    for path in paths:
        try:
            with Image.open(path) as image:
                images.append(image.convert("RGB"))
        except (UnidentifiedImageError, OSError, Image.DecompressionBombError):
            raise CLIError(f"cannot read {path} as an image") from None
    return images


def images_to_tensors(pil_images, resolution: tuple[int, int]):
    import numpy as np
    import torch
    from PIL import Image

    out = []
    for im in pil_images:
        im = im.convert("RGB").resize((resolution[1], resolution[0]), Image.BILINEAR)
        out.append(torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0).permute(2, 0, 1)[None])
    return out


def checkpoint_attention(path: Path, pil_images, *, task: str, layer: int, device: str, dtype: str):
    """The anchor-layer (``layer - 1``) head-averaged text -> visual attention of a checkpoint on the images.

    Returns ``(attn [1, Tq, V*T] float32, grid (h, w), query_mask [1, Tq] bool)`` for the ``V`` given images.
    """
    import torch

    from geoscaffold_kernels.cli.progress import Progress

    integ = integration()
    with Progress("loading checkpoint"):
        policy, size = load_checkpoint(path, device=device, dtype=dtype)
    depth = len(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    if not 1 <= layer < depth:
        raise CLIError(
            f"--layer {layer} must lie in 1..{depth - 1} for this checkpoint ({depth} decoder layers)"
        )
    imgs = images_to_tensors(pil_images, tuple(policy.config.image_resolution))
    mi = policy_inputs(policy, imgs, task=task, path=path, size=size)
    with (
        Progress("anchor-layer attention"),
        torch.no_grad(),
        integ.enable_pruning(policy, ratio=0.0, layer=layer, record=True) as h,
    ):
        policy.model.sample_actions(**mi, num_steps=1)
        attn = h.last_attention.detach().float().cpu()
        qmask = h.last_query_mask.detach().cpu() if h.last_query_mask is not None else None
        grid = tuple(h.grid)
    T = grid[0] * grid[1]
    V = len(pil_images)
    return attn[..., : V * T].contiguous(), grid, qmask
