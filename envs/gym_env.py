"""A single-robot Gymnasium view of :class:`~tb3nav.envs.nav_env.TurtleBot3NavEnv`, registered as
``tb3nav/Stage1-v0`` … ``tb3nav/Stage6-v0``.

It passes :func:`gymnasium.utils.env_checker.check_env` and works with TorchRL's ``GymEnv``::

    >>> import gymnasium as gym, tb3nav.envs  # importing tb3nav.envs registers the ids
    >>> env = gym.make("tb3nav/Stage1-v0", beams=10)
    >>> obs, info = env.reset(seed=0)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from tb3nav.envs import GYM_IDS
from tb3nav.envs.nav_env import INFO_KEYS, OBSERVATION_KEYS, TurtleBot3NavEnv

__all__ = ["TB3NavGymEnv", "register_envs", "GYM_IDS"]



def _box(spec) -> spaces.Box:
    low = spec.space.low[0].cpu().numpy().astype(np.float32)
    high = spec.space.high[0].cpu().numpy().astype(np.float32)
    return spaces.Box(low=low, high=high, dtype=np.float32)


class TB3NavGymEnv(gym.Env):
    """One robot of the navigation task as a ``gymnasium.Env``.

    Observation: a ``Dict`` of ``observation``, ``lidar``, ``goal``, ``prev_action`` (float32 boxes, the TorchRL env's
    keys); action: ``Box([0, -1], [1, 1])``; ``info`` holds ``success``, ``collision``, ``timeout``. Timeouts come
    back as ``truncated``. Keyword arguments are :class:`~tb3nav.envs.nav_env.NavEnvConfig` fields
    (``num_robots`` is fixed to 1).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1 / 0.15}

    def __init__(self, render_mode: str | None = None, **config: Any):
        if config.pop("num_robots", 1) != 1:
            raise ValueError("num_robots: the Gymnasium env is single-robot; use TurtleBot3NavEnv for N robots")
        # TorchRL's GymEnv passes frameskip=1 to every env it makes (meant for Atari); skipping frames would change
        # the task's 0.15 s control period, so only 1 is accepted.
        frameskip = config.pop("frameskip", 1)
        if frameskip != 1:
            raise ValueError(f"frameskip: only 1 is supported (one step = 0.15 s), got {frameskip!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} is not one of None, 'rgb_array'")
        self.render_mode = render_mode
        self._env = TurtleBot3NavEnv(num_robots=1, seed=0, **config)
        spec = self._env.observation_spec
        self.observation_space = spaces.Dict({k: _box(spec[k]) for k in ("observation", *OBSERVATION_KEYS)})
        self.action_space = _box(self._env.action_spec)
        self._td: TensorDict | None = None

    def _obs(self, td: TensorDict) -> dict[str, np.ndarray]:
        return {k: td.get(k)[0].cpu().numpy().astype(np.float32) for k in ("observation", *OBSERVATION_KEYS)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        return self._obs(self._td), {k: False for k in INFO_KEYS}

    def step(self, action):
        if self._td is None:
            raise RuntimeError("step() called before reset()")
        act = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, -1)
        td = self._env.step(self._td.set("action", act))["next"]
        self._td = td.exclude("reward", "done", "terminated", "truncated")
        info = {k: bool(td.get(k)[0, 0]) for k in INFO_KEYS}
        return (
            self._obs(td),
            float(td.get("reward")[0, 0]),
            bool(td.get("terminated")[0, 0]),
            bool(td.get("truncated")[0, 0]),
            info,
        )

    def render(self):
        if self.render_mode == "rgb_array":
            return self._env.render(0)
        return None

    def close(self):
        self._env.close()


def register_envs() -> None:
    """Register ``tb3nav/Stage{1..6}-v0`` with Gymnasium (idempotent; importing ``tb3nav.envs`` already does)."""
    from tb3nav.envs import _register

    _register()
