"""Stable-Baselines3's own SAC / TD3 / DDPG update at tb3nav's sizes: the reference of ``bench_learner``'s ``vs_sb3``.

SB3 is a benchmark extra (``pip install -e '.[bench]'``), imported only here. :func:`make_sb3_learner` builds SB3's
algorithm on a spaces-only env (SB3 needs one to size its networks; it is never stepped) with the record's
observation width, action bounds, hidden sizes, batch size, discount, tau, learning rates and critic count, fills
its replay buffer with random transitions, and returns a callable that runs ``train(gradient_steps=n,
batch_size=...)``: SB3's whole update, its replay sampling included, as ``update(replay.sample())`` is in tb3nav.
"""

from __future__ import annotations

import numpy as np

__all__ = ["make_sb3_learner"]

#: random transitions put into SB3's buffer before timing (enough that a batch of 128 never repeats itself)
PREFILL = 4096


def _spaces_env(observation_dim: int, low: np.ndarray, high: np.ndarray):
    import gymnasium as gym

    class SpacesOnly(gym.Env):
        """An env SB3 reads only the spaces of."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (observation_dim,), np.float32)
        action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(observation_dim, np.float32), {}

        def step(self, action):
            return np.zeros(observation_dim, np.float32), 0.0, False, False, {}

    return SpacesOnly()


def make_sb3_learner(algo_name: str, cfg, observation_dim: int, low, high, seed: int = 0, with_policy: bool = False):
    """SB3's ``algo_name`` (``sac``, ``td3`` or ``ddpg``) with ``cfg``'s sizes; returns ``train(n_updates)`` (and
    SB3's policy module, with ``with_policy``)."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import configure

    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    env = _spaces_env(observation_dim, low, high)
    net_arch = {"pi": list(cfg.actor_hidden), "qf": list(cfg.critic_hidden)}
    common = {"buffer_size": max(PREFILL, int(cfg.batch_size)), "batch_size": int(cfg.batch_size),
              "gamma": float(cfg.gamma), "tau": float(cfg.tau), "learning_starts": 0, "device": "cpu",
              "seed": seed, "verbose": 0}
    policy_kwargs = {"net_arch": net_arch, "n_critics": int(cfg.num_critics)}
    if algo_name == "sac":
        model = sb3.SAC("MlpPolicy", env, learning_rate=float(cfg.critic_lr), policy_kwargs=policy_kwargs, **common)
    elif algo_name in ("td3", "ddpg"):
        # SB3's DDPG is its TD3 with one critic, policy_delay 1 and no target smoothing: the options tb3nav's use.
        model = sb3.TD3("MlpPolicy", env, learning_rate=float(cfg.critic_lr), policy_kwargs=policy_kwargs,
                        policy_delay=int(cfg.actor_delay), target_policy_noise=float(cfg.policy_noise),
                        target_noise_clip=float(cfg.noise_clip), **common)
    else:
        raise ValueError(f"no SB3 reference for {algo_name!r}; allowed: sac, td3, ddpg")
    model.set_logger(configure(None, []))  # SB3's train() records its losses; nothing is written
    rng = np.random.default_rng(seed)
    n = PREFILL
    obs = rng.standard_normal((n, 1, observation_dim)).astype(np.float32)
    next_obs = rng.standard_normal((n, 1, observation_dim)).astype(np.float32)
    actions = (low + (high - low) * rng.random((n, 1, low.size))).astype(np.float32)
    rewards = rng.standard_normal((n, 1)).astype(np.float32)
    dones = rng.random((n, 1)) < 0.01
    for i in range(n):
        model.replay_buffer.add(obs[i], next_obs[i], actions[i], rewards[i], dones[i], [{}])

    def train(n_updates: int) -> None:
        model.train(gradient_steps=n_updates, batch_size=int(cfg.batch_size))

    return (train, model.policy) if with_policy else train
