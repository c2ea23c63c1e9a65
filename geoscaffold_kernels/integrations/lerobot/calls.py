"""Reading and replacing one argument of a call to a lerobot method that may take it by position or keyword."""

from __future__ import annotations

import inspect
from typing import Any


def argument_index(function: Any, name: str) -> int:
    """Position of parameter ``name`` in a bound method's signature (lerobot passes it by keyword today)."""
    return list(inspect.signature(function).parameters).index(name)


def argument_of(args: tuple, kwargs: dict, index: int, name: str) -> Any:
    """The argument ``name`` (position ``index``) of a call, by keyword or by position."""
    return kwargs[name] if name in kwargs else args[index]


def replace_argument(args: tuple, kwargs: dict, index: int, name: str, value: Any) -> tuple[tuple, dict]:
    """``(args, kwargs)`` of a call with its argument ``name`` (position ``index``) replaced by ``value``."""
    if name in kwargs:
        return args, {**kwargs, name: value}
    return (*args[:index], value, *args[index + 1:]), kwargs
