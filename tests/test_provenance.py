"""The provenance header every results file and demo.json carries."""

from __future__ import annotations

import datetime

import torch

from geoscaffold_kernels.provenance import card_name, provenance


def test_provenance_names_card_versions_date_and_command():
    p = provenance("cpu", command=["geoscaffold", "demo", "--out", "a b"])
    assert p["card"].startswith("CPU (") and p["card"] == card_name("cpu")
    assert p["torch"] == torch.__version__ and p["python"].count(".") == 2
    assert set(p) >= {"cuda", "triton", "lerobot", "transformers"}
    assert p["command"] == "geoscaffold demo --out 'a b'"  # shell-quoted: it can be pasted back
    assert datetime.datetime.fromisoformat(p["date"]).tzinfo is not None


def test_default_command_is_this_process():
    assert "pytest" in provenance("cpu")["command"]
