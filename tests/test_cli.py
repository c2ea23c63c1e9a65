"""The ``geoscaffold`` command: every subcommand end to end on CPU, and its error paths.

Subcommands run in-process through ``main(argv)`` (fast); two subprocess tests check the module entry point
and that a bad argument gives one line and no traceback from a real process.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from geoscaffold_kernels.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_png(path: Path, *, min_size: tuple[int, int] = (200, 150)) -> Image.Image:
    assert path.is_file(), path
    with Image.open(path) as im:
        im.verify()
    im = Image.open(path)
    assert im.format == "PNG"
    assert im.width >= min_size[0] and im.height >= min_size[1], im.size
    assert len(set(im.convert("RGB").resize((64, 64)).tobytes())) > 8  # not a blank canvas
    return im


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("geoscaffold") and "error:" in lines[0], err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, err)


# ------------------------------------------------------------------------------------------------- help


@pytest.mark.parametrize(
    "cmd", [[], ["demo"], ["radius"], ["viz"]], ids=lambda c: c[0] if c else "top"
)
def test_help_everywhere(capsys, cmd):
    with pytest.raises(SystemExit) as e:
        main([*cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: geoscaffold")
    assert "--help" in out
    if cmd:
        assert "--out" in out


def test_no_command_prints_help_and_fails(capsys):
    rc, out, _ = run_cli(capsys)
    assert rc == 2 and "demo" in out and "radius" in out


def test_python_dash_m_entry_point_and_one_line_error():
    ok = subprocess.run(
        [sys.executable, "-m", "geoscaffold_kernels", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=False,
    )
    assert ok.returncode == 0 and "demo" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "geoscaffold_kernels", "viz", "--ratio", "1.5"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [bad.stderr.strip()]
    assert "out of range" in bad.stderr and "Traceback" not in bad.stderr


# ----------------------------------------------------------------------------------------------- radius


def test_radius_shows_the_stride_random_reversal(capsys, tmp_path):
    rc, out, _ = run_cli(capsys, "radius", "--seeds", "24", "--out", str(tmp_path), "-q")
    assert rc == 0
    data = json.loads((tmp_path / "radius.json").read_text())
    from geoscaffold_kernels import METHODS

    assert set(data["presets"]) == set(METHODS)
    assert data["ratios"] == pytest.approx([0.7 + 0.025 * i for i in range(11)])
    assert data["keep"] == [76, 70, 64, 57, 51, 44, 38, 32, 25, 19, 12]
    i85, i875 = data["ratios"].index(0.85), data["ratios"].index(0.875)
    stride, rand = data["presets"]["stride"], data["presets"]["random"]
    assert rand["random"] and not stride["random"]
    # the reversal: stride covers better than random at 0.85 and worse at 0.875
    assert stride["mean"][i85] < rand["mean"][i85]
    assert stride["mean"][i875] > rand["mean"][i875]
    # keep = 32 on 16 x 16 makes the stride step 8: columns 0 and 8 only, so column 15 is 7 away
    assert stride["mean"][i875] == pytest.approx(7.0)
    assert stride["std"][i875] == 0.0
    assert rand["std"][i875] > 0  # random really varies over samples
    # geoscaffold keeps one token per 4 x 4 region at least: better than random from R = 0.8 to 0.925
    geo = data["presets"]["geoscaffold"]
    assert all(g < r for g, r in zip(geo["mean"][4:10], rand["mean"][4:10]))
    for v in data["presets"].values():
        assert all(lo <= m <= hi for lo, m, hi in zip(v["min"], v["mean"], v["max"]))
        assert all(0 < m < math.hypot(15, 15) for m in v["mean"])
    assert any(f["from"] == 0.85 and f["to"] == 0.875 for f in data["reversals"]["stride_vs_random"])
    assert "R=0.85: stride" in out and "< random" in out and "> random" in out
    assert "region_stride_center" in out
    assert_png(tmp_path / "radius.png", min_size=(800, 500))


def test_radius_subset_and_range_syntax(capsys, tmp_path):
    rc, _out, _ = run_cli(
        capsys,
        "radius",
        "--presets",
        "stride,global_fps",
        "--ratios",
        "0.5:0.6:0.05",
        "--seeds",
        "2",
        "--out",
        str(tmp_path),
        "--no-plot",
        "-q",
    )
    assert rc == 0
    data = json.loads((tmp_path / "radius.json").read_text())
    assert list(data["presets"]) == ["stride", "global_fps"]
    assert data["ratios"] == [0.5, 0.55, 0.6] and data["keep"] == [128, 115, 102]
    assert not (tmp_path / "radius.png").exists()


# -------------------------------------------------------------------------------------------------- viz


def _check_viz_json(path: Path, presets: list[str], *, keep: int, views: int, T: int = 256) -> dict:
    data = json.loads(path.read_text())
    assert data["keep"] == keep and data["views"] == views
    assert list(data["presets"]) == presets
    for p in presets:
        kept = data["presets"][p]["kept"]
        assert len(kept) == views
        for v in kept:
            assert len(v) == keep and len(set(v)) == keep and v == sorted(v)
            assert all(0 <= t < T for t in v)
        assert len(data["presets"][p]["coverage_radius"]) == views
    return data


def test_viz_on_a_grid(capsys, tmp_path):
    rc, out, _ = run_cli(capsys, "viz", "--out", str(tmp_path), "-q")
    assert rc == 0
    presets = ["geoscaffold", "fastv", "random", "stride"]
    data = _check_viz_json(tmp_path / "viz.json", presets, keep=32, views=1)
    assert data["presets"]["stride"]["kept"][0] == [8 * i for i in range(32)]
    assert data["presets"]["stride"]["coverage_radius"] == [7.0]
    assert "synthetic" in data["attention"]
    im = assert_png(tmp_path / "viz.png", min_size=(5 * 16 * 22, 16 * 22))
    assert im.width > im.height
    assert "keep 32 of 256" in out


def test_viz_over_image_files(capsys, tmp_path):
    from geoscaffold_kernels.viz import synthetic_scene

    a, b = tmp_path / "front.png", tmp_path / "wrist.jpg"
    synthetic_scene(0).save(a)
    synthetic_scene(1).resize((320, 240)).save(b)
    out_dir = tmp_path / "out"
    argv = ["viz", "--image", str(a), str(b), "--presets", "geoscaffold,region_fps_corner", "--ratio", "0.8"]
    rc, _, _ = run_cli(capsys, *argv, "--out", str(out_dir), "--name", "scene", "-q")
    assert rc == 0
    data = _check_viz_json(out_dir / "scene.json", ["geoscaffold", "region_fps_corner"], keep=51, views=2)
    assert data["images"] == [str(a), str(b)]
    assert_png(out_dir / "scene.png", min_size=(3 * 16 * 22, 2 * 16 * 22))
    assert not (out_dir / "viz.png").exists()


# ------------------------------------------------------------------------------------------- error paths


def _policy_folder(tmp_path: Path, kind: str) -> Path:
    d = tmp_path / f"ckpt_{kind}"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"type": kind}))
    (d / "model.safetensors").write_bytes(b"")
    return d


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["viz", "--image", "/nonexistent/cam.png"], ["file not found", "/nonexistent/cam.png"]),
        (["viz", "--presets", "geoscaffold,nope"], ["unknown preset 'nope'", "fastv"]),
        (["radius", "--presets", "bogus"], ["unknown preset 'bogus'"]),
        (["viz", "--ratio", "1.0"], ["out of range"]),
        (["viz", "--ratio", "-0.1"], ["out of range"]),
        (["viz", "--ratio", "abc"], ["not a number"]),
        (["radius", "--ratios", "0.7:0.95"], ["start:stop:step"]),
        (["radius", "--ratios", "0.7,0.99,1.2"], ["out of range"]),
        (["radius", "--grid", "16xx"], ["ROWSxCOLS"]),
        (["radius", "--regions", "32x32", "--seeds", "1"], ["do not fit"]),
        (["radius", "--seeds", "0"], ["--seeds"]),
        (["demo", "--policy", "/nonexistent/ckpt"], ["checkpoint folder not found"]),
        (["demo", "--ratios", "0.8,1.0"], ["out of range"]),
        (["demo", "--size", "huge"], ["invalid choice"]),
        (["frobnicate"], ["invalid choice"]),
        (["viz", "--bogus-flag"], ["unrecognized arguments"]),
    ],
    ids=lambda x: "-".join(x)[:40] if isinstance(x, list) else None,
)
def test_bad_arguments_give_one_line(capsys, tmp_path, argv, needles):
    out = ["--out", str(tmp_path)] if argv[0] in ("viz", "radius", "demo") else []  # never write to the cwd
    rc, _, err = run_cli(capsys, *argv, *out)
    assert_one_line_error(rc, err, *needles)


def test_checkpoint_that_is_not_pi0(capsys, tmp_path):
    act = _policy_folder(tmp_path, "act")
    cam = tmp_path / "cam.png"
    Image.new("RGB", (64, 64), (10, 200, 30)).save(cam)
    for cmd in (["demo", "--policy", str(act)], ["viz", "--policy", str(act), "--image", str(cam)]):
        rc, _, err = run_cli(capsys, *cmd, "--out", str(tmp_path / "o"))
        assert_one_line_error(rc, err, "'act'", "pi0")
    no_cfg = tmp_path / "empty"
    no_cfg.mkdir()
    rc, _, err = run_cli(capsys, "demo", "--policy", str(no_cfg))
    assert_one_line_error(rc, err, "no config.json")
    weights = tmp_path / "weights.safetensors"
    weights.write_bytes(b"")
    rc, _, err = run_cli(capsys, "demo", "--policy", str(weights))
    assert_one_line_error(rc, err, "checkpoint folder")


def test_unreadable_image_and_policy_without_image(capsys, tmp_path):
    txt = tmp_path / "notes.png"
    txt.write_text("not an image")
    rc, _, err = run_cli(capsys, "viz", "--image", str(txt), "--out", str(tmp_path / "o"))
    assert_one_line_error(rc, err, "cannot read", "notes.png")
    pi05 = _policy_folder(tmp_path, "pi05")
    rc, _, err = run_cli(capsys, "viz", "--policy", str(pi05), "--out", str(tmp_path / "o"))
    assert_one_line_error(rc, err, "--image")


def test_out_that_is_a_file(capsys, tmp_path):
    f = tmp_path / "taken"
    f.write_text("")
    rc, _, err = run_cli(capsys, "viz", "--out", str(f))
    assert_one_line_error(rc, err, "not a folder")


# ------------------------------------------------------------------------------------------------- demo


def test_demo_tiny_end_to_end(capsys, tmp_path):
    pytest.importorskip("lerobot")
    rc, out, err = run_cli(
        capsys, "demo", "--size", "tiny", "--repeats", "2", "--warmup", "0", "--out", str(tmp_path), "-q"
    )
    assert rc == 0, err
    assert "device: cpu" in out and "dtype: float32" in out
    for col in (
        "image enc ms",
        "prefill ms",
        "denoise ms",
        "total ms",
        "total x",
        "action rel.diff",
        "radius",
    ):
        assert col in out, col
    data = json.loads((tmp_path / "demo.json").read_text())
    for key in (
        "command",
        "date",
        "device",
        "device_name",
        "dtype",
        "policy",
        "versions",
        "cameras",
        "grid",
        "tokens_per_view",
        "prompt_tokens",
        "layer",
        "repeats",
        "runs",
        "pictures",
    ):
        assert key in data, key
    assert data["device"] == "cpu" and data["dtype"] == "float32"
    assert data["latency_statistic"] == "min" and data["repeats"] == 2
    assert data["policy"]["type"] == "pi05" and data["policy"]["size"] == "tiny"
    assert data["versions"]["lerobot"] == "0.6.1"
    assert data["grid"] == [16, 16] and data["cameras"] == 3 and data["prompt_tokens"] == 60
    runs = data["runs"]
    assert [(r["method"], r["ratio"]) for r in runs] == [("unpruned", 0.0)] + [
        (m, r) for r in (0.8, 0.875, 0.9) for m in ("geoscaffold", "fastv")
    ]
    base = runs[0]
    assert (
        base["action_diff"]["max_abs"] == 0.0
    )  # same inputs, same noise: the unpruned policy repeats itself
    for r in runs:
        lat = r["latency_ms"]
        assert set(lat) == {"image_encode", "prefill", "denoise", "total"}
        assert all(math.isfinite(v) and v > 0 for v in lat.values())
        assert all(
            len(v) == 2 and lat[k] == min(v) for k, v in r["latency_samples_ms"].items()
        )  # CPU: fastest
        for k, v in r["speedup"].items():
            assert v == pytest.approx(base["latency_ms"][k] / lat[k])
    for r in runs[1:]:
        assert r["keep"] == {0.8: 51, 0.875: 32, 0.9: 25}[r["ratio"]]
        d = r["action_diff"]
        assert 0 < d["rel_l2"] < 1 and 0 < d["mean_abs"] <= d["max_abs"]  # pruning changes actions, a little
        assert len(r["coverage_radius"]) == 3 and all(0 < x < 22 for x in r["coverage_radius"])
        assert len(r["kept"]) == 3
        for v in r["kept"]:
            assert len(v) == r["keep"] == len(set(v)) and all(0 <= t < 256 for t in v)
        if r["method"] == "geoscaffold":  # a token in each 4 x 4 region, FPS from its center
            assert max(r["coverage_radius"]) <= math.sqrt(8) + 1e-4
    # fewer tokens, fewer denoise FLOPs: not asserted on timings (a loaded CI box is noisy)
    assert data["pictures"] == ["kept_R0.8.png", "kept_R0.875.png", "kept_R0.9.png"]
    for name in data["pictures"]:
        assert_png(tmp_path / name, min_size=(3 * 16 * 22, 3 * 16 * 22))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    pytest.importorskip("lerobot")
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    path = tmp_path_factory.mktemp("ckpt") / "pi05_tiny"
    build_pi05("tiny", seed=3).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def camera_files(tmp_path_factory):
    from geoscaffold_kernels.viz import synthetic_scene

    d = tmp_path_factory.mktemp("cams")
    paths = [d / "front.png", d / "wrist.png"]
    synthetic_scene(0, seed=5).save(paths[0])
    synthetic_scene(1, seed=5).resize((256, 192)).save(paths[1])
    return paths


def test_viz_with_attention_from_a_checkpoint(capsys, tmp_path, tiny_checkpoint, camera_files):
    rc, out, err = run_cli(
        capsys,
        "viz",
        "--policy",
        str(tiny_checkpoint),
        "--image",
        *map(str, camera_files),
        "--presets",
        "geoscaffold,fastv",
        "--out",
        str(tmp_path),
        "-q",
    )
    assert rc == 0, err
    assert "The PI05 model" not in out  # lerobot's loading banner is kept out of the CLI's output
    data = _check_viz_json(tmp_path / "viz.json", ["geoscaffold", "fastv"], keep=32, views=2)
    assert "pi05_tiny" in data["attention"]
    # fastv keeps the top-32 of the mean attention: its kept set differs from a content-free layout
    assert data["presets"]["fastv"]["kept"][0] != [8 * i for i in range(32)]
    assert_png(tmp_path / "viz.png", min_size=(3 * 16 * 22, 2 * 16 * 22))


def test_demo_on_a_checkpoint_with_image_files(capsys, tmp_path, tiny_checkpoint, camera_files):
    rc, _out, err = run_cli(
        capsys,
        "demo",
        "--policy",
        str(tiny_checkpoint),
        "--image",
        *map(str, camera_files),
        "--methods",
        "geoscaffold",
        "--ratios",
        "0.875",
        "--repeats",
        "1",
        "--warmup",
        "0",
        "--out",
        str(tmp_path),
        "-q",
    )
    assert rc == 0, err
    data = json.loads((tmp_path / "demo.json").read_text())
    assert data["policy"]["checkpoint"] == str(tiny_checkpoint) and data["policy"]["size"] == "tiny"
    assert data["cameras"] == 3 and data["valid_cameras"] == 2
    assert data["images"] == [str(p) for p in camera_files]
    (run,) = data["runs"][1:]
    assert run["keep"] == 32 and len(run["kept"]) == 2 and len(run["coverage_radius"]) == 2
    assert run["action_diff"]["rel_l2"] > 0
    assert_png(tmp_path / "kept_R0.875.png", min_size=(2 * 16 * 22, 2 * 16 * 22))  # attention + geoscaffold
    rc, _, err = run_cli(
        capsys,
        "demo",
        "--policy",
        str(tiny_checkpoint),
        "--image",
        *map(str, camera_files * 2),
        "--out",
        str(tmp_path),
        "-q",
    )
    assert_one_line_error(rc, err, "4 file(s)", "3 camera slot(s)")


def test_demo_on_a_missing_gpu_says_so(capsys, tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("lerobot")
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    rc, _, err = run_cli(capsys, "demo", "--device", "cuda", "--out", str(tmp_path))
    assert_one_line_error(rc, err, "no CUDA device")
    assert not (tmp_path / "demo.json").exists()


def test_demo_names_an_unreadable_image(capsys, tmp_path):
    txt = tmp_path / "notes.png"
    txt.write_text("not an image")
    rc, _, err = run_cli(capsys, "demo", "--size", "tiny", "--image", str(txt), "--out", str(tmp_path / "o"), "-q")
    assert_one_line_error(rc, err, "cannot read", "notes.png")
