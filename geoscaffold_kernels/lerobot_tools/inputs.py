"""Synthetic observations for lerobot pi0 / pi0.5 policies (what ``sample_actions`` / ``select_action`` take)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch


def _model_and_config(policy_or_model: Any) -> tuple[Any, Any]:
    model = getattr(policy_or_model, "model", policy_or_model)
    return model, model.config


def make_batch(policy_or_model: Any, batch_size: int = 1, num_cameras: int | None = None,
               masked_cameras: Sequence[int] = (), prompt_lengths: Sequence[int] | None = None,
               seed: int = 0, *, max_length: int | None = None) -> dict[str, Any]:
    """Random images, prompts, state and noise for a pi0 / pi0.5 policy.

    Args:
        policy_or_model: a ``PI05Policy`` / ``PI0Policy`` or their inner ``PI05Pytorch`` / ``PI0Pytorch``.
        batch_size: B.
        num_cameras: camera slots V (default: ``len(config.image_features)``).
        masked_cameras: slots whose image mask is False for the whole batch; their pixels are -1, as
            lerobot fills a missing camera.
        prompt_lengths: valid language tokens per sample (default: all ``max_length``); the rest of each
            row is right-padding with mask False, as lerobot's tokenizer step pads.
        seed: seeds every random tensor (a CPU generator, so the batch is identical on every device).
        max_length: L, the padded prompt length (default ``config.tokenizer_max_length``).

    Returns:
        dict with
        - ``"model_inputs"``: keyword arguments for ``model.sample_actions(**model_inputs)``:
          ``images`` (list of V ``[B, 3, 224, 224]`` float32 in [-1, 1]), ``img_masks`` (list of V ``[B]``
          bool), ``tokens``/``masks`` (pi0.5) or ``lang_tokens``/``lang_masks``/``state`` (pi0) with
          tokens ``[B, L]`` int64 and masks ``[B, L]`` bool, and ``noise`` ``[B, chunk, max_action_dim]``;
        - ``"observation"``: a lerobot batch dict for ``policy.select_action`` / ``predict_action_chunk``
          (images in [0, 1] under ``config.image_features`` keys; missing keys stand for masked slots);
        - ``"noise"``: the same noise tensor.
    """
    model, config = _model_and_config(policy_or_model)
    is_pi0 = hasattr(model, "state_proj")
    device = next(model.parameters()).device
    image_keys = list(config.image_features)
    num_cameras = len(image_keys) if num_cameras is None else num_cameras
    if num_cameras < 1:
        raise ValueError(f"num_cameras must be >= 1, got {num_cameras}")
    for slot in masked_cameras:
        if not 0 <= slot < num_cameras:
            raise ValueError(f"masked_cameras holds {slot}, outside 0..{num_cameras - 1}")
    if len(masked_cameras) >= num_cameras:
        raise ValueError("masked_cameras must leave at least one camera slot valid")
    max_length = config.tokenizer_max_length if max_length is None else max_length
    if prompt_lengths is None:
        prompt_lengths = [max_length] * batch_size
    if len(prompt_lengths) != batch_size or not all(1 <= n <= max_length for n in prompt_lengths):
        raise ValueError(f"prompt_lengths must hold {batch_size} lengths in 1..{max_length}, got {prompt_lengths}")

    generator = torch.Generator().manual_seed(seed)
    size = config.image_resolution
    images, img_masks, observation = [], [], {}
    for slot in range(num_cameras):
        pixels = torch.rand(batch_size, 3, *size, generator=generator)  # [0, 1], lerobot's convention
        valid = slot not in masked_cameras
        if valid and slot < len(image_keys):
            observation[image_keys[slot]] = pixels.to(device)
        images.append((pixels * 2 - 1 if valid else -torch.ones_like(pixels)).to(device))
        img_masks.append(torch.full((batch_size,), valid, dtype=torch.bool, device=device))

    vocab = model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.num_embeddings
    tokens = torch.randint(1, vocab, (batch_size, max_length), generator=generator)
    masks = torch.arange(max_length)[None, :] < torch.tensor(list(prompt_lengths))[:, None]
    tokens = torch.where(masks, tokens, torch.zeros_like(tokens)).to(device)  # pad id 0, as PaliGemma's
    masks = masks.to(device)
    state = torch.randn(batch_size, config.max_state_dim, generator=generator).to(device)
    noise = torch.randn(batch_size, config.chunk_size, config.max_action_dim, generator=generator).to(device)

    observation["observation.language.tokens"] = tokens
    observation["observation.language.attention_mask"] = masks
    observation["observation.state"] = state
    if is_pi0:
        model_inputs = {"images": images, "img_masks": img_masks, "lang_tokens": tokens, "lang_masks": masks,
                        "state": state, "noise": noise}
    else:
        model_inputs = {"images": images, "img_masks": img_masks, "tokens": tokens, "masks": masks, "noise": noise}
    return {"model_inputs": model_inputs, "observation": observation, "noise": noise}
