"""Instance attributes shadowed for the length of a ``with`` block (the seams that live only while a graph records)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

_MISSING = object()


@contextlib.contextmanager
def shadowed(shadows: Sequence[tuple[Any, str, Any]], purpose: str) -> Iterator[None]:
    """Set each ``(obj, name, value)`` as an instance attribute inside the block, and put back what was there.

    Raises on exit if one of them was replaced meanwhile (the replacement is undone with it, which would otherwise
    happen silently); ``purpose`` completes that message ("... was replaced while {purpose}").
    """
    saved = [(obj, name, obj.__dict__.get(name, _MISSING)) for obj, name, _ in shadows]
    for obj, name, ours in shadows:
        setattr(obj, name, ours)
    try:
        yield
    finally:
        replaced = [name for obj, name, ours in shadows if obj.__dict__.get(name) is not ours]
        for obj, name, previous in saved:
            if previous is _MISSING:
                obj.__dict__.pop(name, None)
            else:
                setattr(obj, name, previous)
        if replaced:
            raise RuntimeError(f"{', '.join(replaced)} was replaced while {purpose}; the replacement was undone "
                               "with it")
