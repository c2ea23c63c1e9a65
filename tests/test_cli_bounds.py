"""The CLI bounds what an argument can ask for: values that parse but are impossible (an unknown device, a
huge cell size, a huge grid, a ratio range of millions of points, a clamped prompt length, ...) get one
``geoscaffold: error: ...`` line and exit 2 instead of a traceback, a memory kill or a run of minutes."""

from __future__ import annotations

import subprocess

import pytest
from PIL import Image
from test_cli import ROOT, assert_one_line_error, run_cli

from geoscaffold_kernels.cli import main


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["viz", "--device", "foo"], ["--device", "unknown device 'foo'"]),
        (["demo", "--device", "tpu"], ["unknown device 'tpu'"]),
        (["demo", "--device", "cuda:x"], ["unknown device 'cuda:x'"]),
        (["viz", "--cell", "100000"], ["--cell", "at most 64"]),
        (["viz", "--cell", "1"], ["--cell", "at least 2"]),
        (["viz", "--grid", "256x256"], ["picture would have", "--cell"]),
        (["viz", "--layer", "0"], ["--layer", "at least 1"]),
        (["radius", "--grid", "256x256"], ["token-samples", "at most 8388608"]),
        (
            ["radius", "--grid", "256x256", "--seeds", "64", "--presets", "stride", "--ratios", "0.5"],
            ["sample cells", "at most 2097152"],
        ),
        (["radius", "--ratios", "0:0.99:1e-9"], ["--ratios", "at most 100"]),
        (["radius", "--ratios", ",".join(["0.5"] * 101)], ["--ratios", "101 values"]),
        (["radius", "--seeds", "100000000"], ["--seeds", "at most 4096"]),
        (["radius", "--seeds", "-3"], ["--seeds", "at least 1"]),
        (["radius", "--seed", "-1"], ["--seed", "at least 0"]),
        (["radius", "--seed", str(2**70)], ["--seed", "at most 2147483647"]),
        (["demo", "--repeats", "1000000"], ["--repeats", "at most 100"]),
        (["demo", "--warmup", "-1"], ["--warmup", "at least 0"]),
        (["demo", "--layer", "0"], ["--layer", "at least 1"]),
        (["demo", "--prompt-tokens", "0"], ["--prompt-tokens", "at least 1"]),
        (
            ["demo", "--methods", "all", "--ratios", "0.5:0.9:0.1", "--repeats", "3", "--warmup", "1"],
            ["policy 256 times", "at most 200"],
        ),
    ],
    ids=lambda x: "-".join(x)[:40] if isinstance(x, list) else None,
)
def test_impossible_values_give_one_line(capsys, tmp_path, argv, needles):
    rc, _, err = run_cli(capsys, *argv, "--out", str(tmp_path))
    assert_one_line_error(rc, err, *needles)
    assert not any(tmp_path.iterdir()), "an impossible argument must fail before writing anything"


@pytest.mark.parametrize(
    "cmd, needles",
    [
        (
            "radius",
            [
                "at most 100 values",
                "at most 4096",
                "at most 8388608",
                "at most 2097152",
                "at most 65536 cells",
            ],
        ),
        ("viz", ["at most 64", "at most 40000000", "at most 16"]),
        ("demo", ["at most 100", "at most 20", "not clamped", "2147483647", "at most 200 policy runs"]),
    ],
)
def test_help_states_the_bounds(capsys, cmd, needles):
    with pytest.raises(SystemExit):
        main([cmd, "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for n in needles:
        assert n in text, n


def test_too_many_images(capsys, tmp_path):
    cam = tmp_path / "cam.png"
    Image.new("RGB", (32, 32), (200, 30, 30)).save(cam)
    rc, _, err = run_cli(capsys, "viz", "--image", *[str(cam)] * 17, "--out", str(tmp_path / "o"))
    assert_one_line_error(rc, err, "--image", "at most 16")


def test_decompression_bomb_is_an_unreadable_image(capsys, tmp_path, monkeypatch):
    cam = tmp_path / "big.png"
    Image.new("RGB", (64, 64), (200, 30, 30)).save(cam)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)  # 64 x 64 is more than twice that: PIL refuses
    rc, _, err = run_cli(capsys, "viz", "--image", str(cam), "--out", str(tmp_path / "o"))
    assert_one_line_error(rc, err, "cannot read", "big.png")


def test_report_benchmark_args_with_an_unbalanced_quote(capsys, monkeypatch, tmp_path):
    import torch

    from benchmarks.report import main as report_main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # reach the argument check on any machine
    monkeypatch.setattr(subprocess, "call", lambda *a, **k: pytest.fail("a benchmark ran"))
    rc = report_main(
        ["--run", "--root", str(ROOT), "--results", str(tmp_path / "r"), "--kernel-args", '--shapes "B1']
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("report.py: error: --kernel-args") and "quotation" in err, err
    assert len(err.splitlines()) == 1 and not (tmp_path / "r").exists()


def test_out_with_a_nul_byte(capsys):
    rc, _, err = run_cli(capsys, "viz", "--out", "bad\0dir")
    assert_one_line_error(rc, err, "--out")


@pytest.mark.lerobot
def test_prompt_tokens_beyond_the_slots_is_an_error_not_a_clamp(capsys, tmp_path):
    pytest.importorskip("lerobot")
    rc, _, err = run_cli(
        capsys, "demo", "--size", "tiny", "--prompt-tokens", "5000", "--out", str(tmp_path), "-q"
    )
    assert_one_line_error(rc, err, "--prompt-tokens 5000", "prompt slots")


@pytest.mark.lerobot
def test_cuda_index_that_does_not_exist(capsys, tmp_path):
    pytest.importorskip("lerobot")
    rc, _, err = run_cli(
        capsys, "demo", "--size", "tiny", "--device", "cuda:97", "--out", str(tmp_path), "-q"
    )
    assert_one_line_error(rc, err, "--device cuda:97")
