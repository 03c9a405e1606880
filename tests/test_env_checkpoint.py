"""Exact env state for checkpoints: a fresh env that loads ``checkpoint_state()`` continues bitwise like the
original (TurtleBot3NavEnv.checkpoint_state / load_checkpoint_state)."""

from __future__ import annotations

import io

import pytest
import torch

from tb3nav.envs.nav_env import TurtleBot3NavEnv

KEYS = ("observation", "reward", "done", "terminated", "truncated", "success", "collision", "timeout")
CASES = [("pybullet", "kinematic", stage) for stage in "146"] + [("pybullet", "dynamic", stage) for stage in "26"] \
    + [("tensor", "kinematic", stage) for stage in "36"]


def _actions(steps: int, n: int, seed: int) -> torch.Tensor:
    unit = torch.rand(steps, n, 2, generator=torch.Generator().manual_seed(seed))
    return unit * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])  # over the whole action box


def _run(env, td, actions):
    """Step ``actions`` through ``step_and_maybe_reset`` (partial resets included); every output and pose."""
    outs = []
    for action in actions:
        stepped, td = env.step_and_maybe_reset(td.set("action", action.clone()))
        outs.append((stepped["next"].select(*KEYS).clone(), td["observation"].clone(), env.poses()))
    return outs, td


def _snapshot(env) -> dict:
    """The state through torch.save and torch.load, as a checkpoint file holds it."""
    buffer = io.BytesIO()
    torch.save(env.checkpoint_state(), buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


@pytest.mark.parametrize(("backend", "motion", "stage"), CASES, ids=["-".join(c) for c in CASES])
def test_a_fresh_env_loading_the_state_continues_bitwise(backend, motion, stage):
    options = dict(stage=stage, num_robots=4, beams=10, backend=backend, motion=motion, max_steps=12)
    original = TurtleBot3NavEnv(**options, seed=3)
    fresh = TurtleBot3NavEnv(**options, seed=99)  # another seed: everything must come from the state
    try:
        td = original.reset()
        before, td = _run(original, td, _actions(25, 4, seed=1))
        assert sum(int(out["done"].sum()) for out, _, _ in before) >= 4  # partial resets happened before the snapshot
        state, td_at_snapshot = _snapshot(original), td.clone()
        fresh.reset()
        _run(fresh, fresh.reset(), _actions(7, 4, seed=2))  # a fresh env with a history of its own
        fresh.load_checkpoint_state(state)
        continuation = _actions(100, 4, seed=4)
        expected, _ = _run(original, td, continuation)
        got, _ = _run(fresh, td_at_snapshot, continuation)
        for step, ((out_e, obs_e, poses_e), (out_g, obs_g, poses_g)) in enumerate(zip(expected, got)):
            for key in KEYS:
                assert torch.equal(out_e[key], out_g[key]), (step, key)
            assert torch.equal(obs_e, obs_g), step  # the first observations of new episodes too
            assert torch.equal(poses_e, poses_g), step
        assert torch.equal(original.goals, fresh.goals) and torch.equal(original.step_counts, fresh.step_counts)
    finally:
        original.close()
        fresh.close()


def test_an_unstarted_env_state_loads_as_unstarted():
    original, fresh = TurtleBot3NavEnv(stage="1", num_robots=2, seed=1), TurtleBot3NavEnv(stage="1", num_robots=2)
    fresh.reset()
    fresh.load_checkpoint_state(original.checkpoint_state())
    partial = torch.tensor([[True], [False]])
    a = original.reset(original.reset().set("_reset", partial))  # the first reset covers every robot
    b = fresh.reset(fresh.reset().set("_reset", partial))
    assert torch.equal(a["observation"], b["observation"])


@pytest.mark.parametrize(("field", "value"), [("stage", "2"), ("beams", 360), ("num_robots", 3),
                                              ("backend", "tensor"), ("motion", "dynamic"), ("lidar_noise", False)])
def test_a_mismatching_config_is_refused_naming_the_field(field, value):
    state = TurtleBot3NavEnv(stage="1", num_robots=2, beams=10, seed=0).checkpoint_state()
    other = TurtleBot3NavEnv(**{"stage": "1", "num_robots": 2, "beams": 10, field: value})
    with pytest.raises(ValueError, match=rf"^env\.{field}: the checkpoint's env has .*, this one {value!r}"):
        other.load_checkpoint_state(state)
    goals = other.goals
    with pytest.raises(ValueError, match=r"env checkpoint: missing \['rng'\]"):
        other.load_checkpoint_state({k: v for k, v in state.items() if k != "rng"})
    assert torch.equal(other.goals, goals)  # nothing was loaded
    other.close()


def test_settings_that_change_nothing_computed_may_differ():
    state = TurtleBot3NavEnv(stage="1", num_robots=2, seed=0).checkpoint_state()
    TurtleBot3NavEnv(stage="1", num_robots=2, ray_threads=1).load_checkpoint_state(state)
