"""Access to the ``lerobot_policy_geoscaffold`` plugin distribution (``plugins/`` of this repository)."""

from __future__ import annotations

from types import ModuleType

from geoscaffold_kernels.cli._common import CLIError

INSTALL_HINT = "pip install -e plugins/lerobot_policy_geoscaffold (from a clone of geoscaffold-kernels)"


def import_plugin(module: str = "") -> ModuleType:
    """``lerobot_policy_geoscaffold`` (or one of its modules), or a CLIError saying how to install it."""
    import importlib

    name = "lerobot_policy_geoscaffold" + (f".{module}" if module else "")
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        if error.name and error.name.split(".")[0] == "lerobot_policy_geoscaffold":
            raise CLIError(f"the lerobot plugin is not installed: {INSTALL_HINT}") from None
        raise
