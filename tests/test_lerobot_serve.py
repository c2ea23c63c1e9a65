"""``geoscaffold serve``: lerobot's async policy server accepting the plugin types, serving a pruned chunk."""

from __future__ import annotations

import contextlib
import io
import pickle
import time

import numpy as np
import pytest

pytest.importorskip("lerobot")
pytest.importorskip("grpc", reason="lerobot[async]: installed with plugins/lerobot_policy_geoscaffold")
pytest.importorskip("lerobot_policy_geoscaffold", reason="pip install -e plugins/lerobot_policy_geoscaffold")

from lerobot_plugin_fixtures import ACTION_DIM, CAMERAS, STATE_DIM, pruned_length, save_tiny_checkpoint

from geoscaffold_kernels import keep_count
from geoscaffold_kernels.lerobot_tools.build import lerobot_architecture

pytestmark = pytest.mark.lerobot


class _Context:
    def peer(self) -> str:
        return "test-client"


class _Request:
    def __init__(self, payload: object) -> None:
        self.data = pickle.dumps(payload)


def _features() -> dict[str, dict]:
    """The dataset-style features a robot client sends (``hw_to_dataset_features`` of a robot)."""
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": (STATE_DIM,),
            "names": [f"joint{i}.pos" for i in range(STATE_DIM)],
        }
    }
    for name in CAMERAS:
        features[f"observation.images.{name}"] = {
            "dtype": "image",
            "shape": (48, 64, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def test_serve_accepts_the_plugin_types_and_serves_a_pruned_chunk(tmp_path, monkeypatch):
    from lerobot_policy_geoscaffold.checkpoint import wrap_checkpoint

    monkeypatch.chdir(tmp_path)  # lerobot's server module opens a logs/ folder in the working directory
    from geoscaffold_kernels.cli.serve import prepare_policy_server

    server_module = prepare_policy_server()
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.constants import SUPPORTED_POLICIES
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation

    assert {"pi05_geoscaffold", "pi0_geoscaffold"} <= set(SUPPORTED_POLICIES)
    wrapped = wrap_checkpoint(
        save_tiny_checkpoint(tmp_path / "stock", "pi05"), tmp_path / "wrapped", ratio=0.8
    )
    server = server_module.PolicyServer(PolicyServerConfig())
    specs = RemotePolicyConfig(
        policy_type="pi05_geoscaffold",
        pretrained_name_or_path=str(wrapped),
        lerobot_features=_features(),
        actions_per_chunk=4,
        device="cpu",
    )
    with lerobot_architecture("tiny"), contextlib.redirect_stdout(io.StringIO()):
        server.SendPolicyInstructions(_Request(specs), _Context())
    assert type(server.policy).__name__ == "PI05GeoScaffoldPolicy"

    rng = np.random.default_rng(0)
    raw = {f"joint{i}.pos": float(rng.uniform(-1, 1)) for i in range(STATE_DIM)}
    raw.update({name: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for name in CAMERAS})
    raw["task"] = "pick up the cube"
    actions = server._predict_action_chunk(
        TimedObservation(timestamp=time.time(), timestep=0, observation=raw)
    )
    assert len(actions) == 4 and tuple(actions[0].get_action().shape) == (ACTION_DIM,)
    kept = pruned_length(len(CAMERAS), keep_count(256, 0.8))
    assert server.policy.pruning.last_lengths[-1] == kept < server.policy.pruning.last_lengths[0]


def test_serve_rejects_bad_server_options(capsys):
    from geoscaffold_kernels.cli import main

    assert main(["serve", "--port", "70000"]) == 2
    assert "Port must be between 1 and 65535" in capsys.readouterr().err
