"""Run a lerobot console command on tiny checkpoints: ``python tests/tiny_lerobot.py lerobot-eval ...``.

lerobot hard-codes pi0 / pi0.5's Gemma sizes, so a tiny random checkpoint (``lerobot_plugin_fixtures``)
only loads while ``lerobot_architecture("tiny")`` shrinks them. This launcher enters that block and then
calls the command's own entry point (from lerobot's installed metadata) with the remaining arguments;
nothing else about the command changes.
"""

from __future__ import annotations

import sys
from importlib.metadata import entry_points

from geoscaffold_kernels.lerobot_tools.build import lerobot_architecture


def main() -> int:
    name, *args = sys.argv[1:]
    (entry,) = entry_points(group="console_scripts", name=name)
    sys.argv = [name, *args]
    with lerobot_architecture("tiny"):
        return entry.load()() or 0


if __name__ == "__main__":
    sys.exit(main())
