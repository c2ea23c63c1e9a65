"""Turn a local pi0.5 / pi0 checkpoint folder into a ``pi05_geoscaffold`` / ``pi0_geoscaffold`` one.

The new folder holds a new ``config.json`` (SRC's, every field kept, ``type`` changed, the pruning fields
added) and a link to every other file of SRC (weights, processor pipelines and their state, train config,
model card), so no weights are copied. lerobot reads the folder as any checkpoint:
``lerobot-eval --policy.path=DST --policy.pruning_ratio=0.875 ...``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import fields
from pathlib import Path
from typing import Any, Literal

from .graph_fields import GraphFields
from .pruning_fields import BASE_TYPES, PLUGIN_TYPES, PruningFields

CONFIG_NAME = "config.json"
LinkMode = Literal["symlink", "hardlink"]
PRUNING_FIELD_NAMES = tuple(f.name for f in fields(PruningFields))
GRAPH_FIELD_NAMES = tuple(f.name for f in fields(GraphFields))


def read_config(folder: str | os.PathLike) -> dict[str, Any]:
    path = Path(folder) / CONFIG_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{folder} is not a lerobot checkpoint folder: it has no {CONFIG_NAME}")
    with open(path) as f:
        return json.load(f)


def _clear_wrapped(dst: Path) -> None:
    """Remove a folder that this module wrote (its config is a plugin type), refuse anything else."""
    config = read_config(dst) if (dst / CONFIG_NAME).is_file() else {}
    if config.get("type") not in BASE_TYPES:
        raise FileExistsError(f"{dst} exists and is not a wrapped checkpoint; refusing to overwrite it")
    for entry in dst.iterdir():
        if entry.is_symlink() or entry.is_file():
            entry.unlink()
        else:
            shutil.rmtree(entry)


def _link(target: Path, link: Path, mode: LinkMode) -> None:
    if mode == "symlink":
        link.symlink_to(target, target_is_directory=target.is_dir())
    elif target.is_dir():
        shutil.copytree(target, link, copy_function=os.link)
    else:
        os.link(target, link)


def wrap_checkpoint(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    link: LinkMode = "symlink",
    overwrite: bool = False,
    cuda_graph: bool | None = None,
    cuda_graph_compile_blocks: bool | None = None,
    cuda_graph_images_together: bool | None = None,
    cuda_graph_merge_projections: bool | str | None = None,
    cuda_graph_compile_layers: bool | None = None,
    **pruning: Any,
) -> Path:
    """Write DST: SRC's checkpoint as the plugin type, with the given pruning fields.

    Args:
        src: a local folder saved by ``save_pretrained`` of a ``pi05`` / ``pi0`` policy, or an already wrapped
            one (DST then links to the files SRC's links point to).
        dst: the folder to write; it must not exist, or be empty, or (with ``overwrite``) be a wrapped one.
        link: "symlink" (absolute links to SRC's files; DST may move, SRC may not) or "hardlink"
            (same filesystem; survives SRC being moved or deleted).
        cuda_graph, cuda_graph_compile_blocks, cuda_graph_images_together, cuda_graph_merge_projections,
        cuda_graph_compile_layers: the
            whole-call graph fields of :class:`GraphFields` (the robot
            client of lerobot's policy server sends only a checkpoint path, so this is how a served policy gets
            them); None keeps SRC's value when SRC is wrapped, else the default (off).
        pruning: pruning fields without their ``pruning_`` prefix (``ratio=0.8``, ``method="fastv"``,
            ``keep=51``, ``layer``, ``regions``, ``rho``, ``drop_padding``); unnamed ones keep SRC's value
            when SRC is wrapped, else the defaults of :class:`PruningFields`.

    Returns:
        DST as a Path.

    Raises:
        FileNotFoundError: SRC has no ``config.json``.
        FileExistsError: DST exists, is not empty and is not a wrapped checkpoint (or ``overwrite`` is off).
        ValueError: SRC is not a pi0.5 / pi0 checkpoint, a pruning field is unknown or out of range.
        TypeError: a pruning field has the wrong type.
    """
    src, dst = Path(src).expanduser().resolve(), Path(dst).expanduser().absolute()
    if link not in ("symlink", "hardlink"):
        raise ValueError(f"link must be 'symlink' or 'hardlink', got {link!r}")
    source = read_config(src)
    kind = source.get("type")
    if kind not in PLUGIN_TYPES and kind not in BASE_TYPES:  # PLUGIN_TYPES: stock -> plugin
        raise ValueError(f"{src} holds a {kind!r} policy; wrap-checkpoint takes pi05 or pi0 checkpoints")
    unknown = sorted(set(pruning) - {name.removeprefix("pruning_") for name in PRUNING_FIELD_NAMES})
    if unknown:
        raise ValueError(
            f"unknown pruning field(s) {', '.join(unknown)}; expected "
            f"{', '.join(n.removeprefix('pruning_') for n in PRUNING_FIELD_NAMES)}"
        )
    # a wrapped SRC keeps its own values for the fields not named; a stock one starts from the defaults
    current = {name: source.get(name, getattr(PruningFields, name)) for name in PRUNING_FIELD_NAMES}
    values = PruningFields(**{**current, **{f"pruning_{k}": v for k, v in pruning.items()}})
    values.validate_pruning_fields()
    named = {"cuda_graph": cuda_graph, "cuda_graph_compile_blocks": cuda_graph_compile_blocks,
             "cuda_graph_images_together": cuda_graph_images_together,
             "cuda_graph_merge_projections": cuda_graph_merge_projections,
             "cuda_graph_compile_layers": cuda_graph_compile_layers}
    graph = GraphFields(**{name: named[name] if named[name] is not None else source.get(name, getattr(GraphFields, name))
                           for name in GRAPH_FIELD_NAMES})
    graph.compile_model = bool(source.get("compile_model", False))  # the one PI05Config field it checks
    graph.validate_graph_fields()

    if dst == src:
        raise ValueError("DST must differ from SRC")
    if dst.exists() and any(dst.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{dst} exists and is not empty (pass overwrite / --force to replace a wrapped checkpoint)"
            )
        _clear_wrapped(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for entry in sorted(src.iterdir()):
        if entry.name != CONFIG_NAME:
            _link(entry.resolve(), dst / entry.name, link)
    config = {**source, "type": PLUGIN_TYPES.get(kind, kind)}
    for name in PRUNING_FIELD_NAMES:
        value = getattr(values, name)
        config[name] = list(value) if isinstance(value, tuple) else value
    for name in GRAPH_FIELD_NAMES:
        config[name] = getattr(graph, name)
    with open(dst / CONFIG_NAME, "w") as f:
        json.dump(config, f, indent=4)
    return dst
