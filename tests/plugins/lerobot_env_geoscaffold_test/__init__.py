"""A lerobot env plugin of the tests: ``--env.type=geoscaffold_test``, LIBERO's observation layout on CPU.

The real LIBERO env cannot run in CI: hf-libero downloads its scene assets from a model hub at first use,
and CI reaches PyPI only. This env has what lerobot-eval needs from LIBERO (two cameras ``image`` /
``image2`` as ``pixels``, an 8-dim ``agent_pos`` state, 7-dim actions, a ``task_description``) and
nothing physical: its images are a fixed random pattern shifted by the last action, and an episode
succeeds when every action it was given was finite and of shape ``[7]``, so ``pc_success`` tests the
plumbing (env -> processors -> pruned policy -> env), not a skill.

lerobot's ``register_third_party_plugins`` imports it when a distribution ``lerobot_env_geoscaffold_test``
is installed; the tests make one visible by writing its ``.dist-info`` into a folder on ``PYTHONPATH``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

SUITE = "geoscaffold_test"
ACTION_DIM = 7
STATE_DIM = 8


class PlumbingEnv(gym.Env):
    """``obs = {"pixels": {"image", "image2": [H, W, 3] uint8}, "agent_pos": [8] float32}``."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str, episode_length: int, height: int, width: int) -> None:
        self.task = self.task_description = task
        self._max_episode_steps = episode_length
        self._shape = (height, width, 3)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {name: gym.spaces.Box(0, 255, self._shape, np.uint8) for name in ("image", "image2")}
                ),
                "agent_pos": gym.spaces.Box(-1, 1, (STATE_DIM,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1, 1, (ACTION_DIM,), np.float32)
        self._pattern = np.zeros(self._shape, np.uint8)
        self._steps = 0
        self._valid = True
        self._last = np.zeros(ACTION_DIM, np.float32)

    def _observation(self) -> dict:
        shift = int(np.nan_to_num(self._last[0]) * 4)
        image = np.roll(self._pattern, shift, axis=1)
        state = np.concatenate([np.tanh(np.nan_to_num(self._last)), [self._steps / self._max_episode_steps]])
        return {
            "pixels": {"image": image, "image2": image[::-1].copy()},
            "agent_pos": state.astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pattern = self.np_random.integers(0, 256, self._shape, dtype=np.uint8)
        self._steps, self._valid = 0, True
        self._last = np.zeros(ACTION_DIM, np.float32)
        return self._observation(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action)
        self._valid &= action.shape == (ACTION_DIM,) and bool(np.isfinite(action).all())
        self._last = (
            action.astype(np.float32).reshape(-1)[:ACTION_DIM] if action.size >= ACTION_DIM else self._last
        )
        self._steps += 1
        done = self._steps >= self._max_episode_steps
        success = done and self._valid
        return self._observation(), float(success), done, False, {"is_success": success}

    def render(self):
        return self._observation()["pixels"]["image"]


@EnvConfig.register_subclass(SUITE)
@dataclass
class GeoScaffoldTestEnv(EnvConfig):
    task: str | None = "pick up the cube"
    fps: int = 10
    episode_length: int = 6
    observation_height: int = 32
    observation_width: int = 32
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            "action": "action",
            "agent_pos": "observation.state",
            "pixels/image": "observation.images.image",
            "pixels/image2": "observation.images.image2",
        }
    )

    def __post_init__(self) -> None:
        shape = (self.observation_height, self.observation_width, 3)
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "pixels/image": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
            "pixels/image2": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
        }

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "episode_length": self.episode_length,
            "height": self.observation_height,
            "width": self.observation_width,
        }

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        envs = [lambda: PlumbingEnv(**self.gym_kwargs) for _ in range(n_envs)]
        return {SUITE: {0: gym.vector.SyncVectorEnv(envs)}}
