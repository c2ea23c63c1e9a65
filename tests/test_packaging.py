"""What the wheel holds: the op's package only; the oracle, benchmark reporting and offline compilation stay
in the repository (the tests import them from the checkout)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_only_the_package():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = find_packages(ROOT, include=config["packages"]["find"]["include"])
    assert packages and all(p.split(".")[0] == "geoscaffold_kernels" for p in packages), packages
    assert "geoscaffold_kernels.viz" in packages
    folders = [ROOT / p.replace(".", "/") for p in packages]
    shipped = {f.relative_to(ROOT).as_posix() for folder in folders for f in folder.glob("*.py")}
    for development_only in ("results_table.py", "offline.py", "bench.py"):
        assert not any(f.endswith("/" + development_only) for f in shipped), development_only


def test_the_launch_configurations_ship_with_the_package():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "launch_configs.json" in config["package-data"]["geoscaffold_kernels"]
    assert (ROOT / "geoscaffold_kernels" / "launch_configs.json").is_file()
