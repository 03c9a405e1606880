"""Golden rollouts: a fixed seed and fixed actions on every stage, both backends, 10 and 360 beams.

Recorded once on the code before a behaviour-preserving rewrite (``python tests/golden_rollouts.py record`` writes
``tests/data/golden_rollouts.npz``); ``tests/test_golden_rollouts.py`` replays them and requires
rewards and flags identical, observations and poses within 1e-6.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from tb3nav.envs.nav_env import TurtleBot3NavEnv

GOLDEN_PATH = Path(__file__).parent / "data" / "golden_rollouts.npz"
STEPS = 300
NUM_ROBOTS = 2
SEED = 0
FLAG_KEYS = ("terminated", "truncated", "done", "success", "collision", "timeout")

#: (stage, backend, beams, motion): every stage x both backends x both beam counts, kinematic; plus PyBullet's
#: dynamic motion at 10 beams on every stage (stage 6's free walls move only there).
CASES = [
    (stage, backend, beams, "kinematic")
    for stage in "123456" for backend in ("pybullet", "tensor") for beams in (10, 360)
] + [(stage, "pybullet", 10, "dynamic") for stage in "123456"]


def case_name(stage: str, backend: str, beams: int, motion: str) -> str:
    return f"stage{stage}-{backend}-{beams}-{motion}"


def fixed_actions() -> torch.Tensor:
    """``[STEPS, N, 2]`` actions in the env's box, the same for every case: mostly forward, turning by a rate held
    for 15 steps, so that robots reach walls, obstacles and goals and episodes end and restart."""
    gen = torch.Generator().manual_seed(1234)
    linear = 0.5 + 0.5 * torch.rand(STEPS, NUM_ROBOTS, generator=gen)
    turn = (2 * torch.rand(STEPS // 15 + 1, NUM_ROBOTS, generator=gen) - 1).repeat_interleave(15, 0)[:STEPS]
    return torch.stack([linear, turn], -1)


def rollout(stage: str, backend: str, beams: int, motion: str) -> dict[str, np.ndarray]:
    """One case: what every step returns (before any reset), the poses after it, and the first observation of every
    episode that the step's end started."""
    env = TurtleBot3NavEnv(stage=stage, num_robots=NUM_ROBOTS, beams=beams, backend=backend, motion=motion, seed=SEED)
    try:
        td = env.reset()
        out: dict[str, list] = {k: [] for k in ("observation", "next_observation", "reward", "poses", *FLAG_KEYS)}
        for action in fixed_actions():
            td["action"] = action
            td, next_td = env.step_and_maybe_reset(td)
            out["observation"].append(next_td["observation"].clone())
            out["next_observation"].append(td["next", "observation"].clone())
            out["reward"].append(td["next", "reward"].clone())
            for key in FLAG_KEYS:
                out[key].append(td["next", key].clone())
            out["poses"].append(env.poses())
            td = next_td
        arrays = {k: torch.stack(v).numpy() for k, v in out.items()}
        # After a step the policy sees the step's observation, or the start observation of a new episode where the
        # step ended one: keep only the latter rows (the rest repeat next_observation).
        arrays["observation"] = arrays["observation"][arrays["done"][..., 0]]
        return arrays
    finally:
        env.close()


def record(path: Path = GOLDEN_PATH) -> None:
    arrays = {}
    for case in CASES:
        for key, value in rollout(*case).items():
            arrays[f"{case_name(*case)}/{key}"] = value
        print(case_name(*case), "done", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    if sys.argv[1:] != ["record"]:
        sys.exit("usage: python tests/golden_rollouts.py record")
    record()
