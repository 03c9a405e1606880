"""tb3nav.envs: the TurtleBot3 navigation stages, simulators and the batched TorchRL env.

Importing this package registers the Gymnasium ids ``tb3nav/Stage1-v0`` … ``tb3nav/Stage6-v0`` (cheap: the entry
point is imported only when an env is made).
"""

from __future__ import annotations


#: Gymnasium ids, one per stage (``stage1`` ... ``stage6``).
GYM_IDS = tuple(f"tb3nav/Stage{k}-v0" for k in range(1, 7))


def _register() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    for k, env_id in enumerate(GYM_IDS, start=1):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="tb3nav.envs.gym_env:TB3NavGymEnv", kwargs={"stage": str(k)})


_register()
