"""Contract tests of the batched navigation env, on every backend (Gymnasium's checker and TorchRL's spec check
are the models): specs, seeding, reset masks, terminated vs truncated, rewards, bad input."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import tb3nav.envs  # noqa: F401  (registers the Gymnasium ids)
from conftest import random_body_velocities
from tb3nav.envs.nav_env import NavEnvConfig, TurtleBot3NavEnv, make_env
from tb3nav.envs.simulator import beam_angles
from tb3nav.envs.stages import known_stages, load_stage

BACKENDS = ["pybullet", "tensor"]


def make(backend="pybullet", **kw):
    kw.setdefault("num_robots", 3)
    kw.setdefault("seed", 0)
    return TurtleBot3NavEnv(backend=backend, **kw)


def random_actions(n, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(steps, n, 2, generator=g)
    return torch.stack([u[..., 0], 2 * u[..., 1] - 1], dim=-1)


@pytest.mark.parametrize("stage", known_stages())
@pytest.mark.parametrize("beams", [10, 360])
@pytest.mark.parametrize("backend,motion",
                         [("pybullet", "kinematic"), ("pybullet", "dynamic"), ("tensor", "kinematic")])
def test_check_env_specs(stage, beams, backend, motion):
    env = make(backend, stage=stage, beams=beams, motion=motion, num_robots=2)
    check_env_specs(env, seed=1)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "observation"].shape == (2, 5, beams + 4)
    assert td["next", "reward"].shape == (2, 5, 1)
    assert td["next", "lidar"].shape == (2, 5, beams)
    obs = td["next", "observation"]
    spec = env.observation_spec["observation"]
    low, high = spec.space.low[:, None], spec.space.high[:, None]  # [N, 1, D] against [N, T, D]
    assert bool(((obs >= low) & (obs <= high)).all())
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_seed_same_rollout_and_different_seed_differs(backend):
    def run(seed):
        env = make(backend, stage="4", num_robots=4, seed=seed, max_steps=20)
        td = env.reset()
        outs = []
        for action in random_actions(4, 60):
            stepped, td = env.step_and_maybe_reset(td.set("action", action))
            outs.append(stepped["next"].select("observation", "reward", "done").clone())
        goals = env.goals
        env.close()
        return torch.stack(outs), goals

    a, ga = run(7)
    b, gb = run(7)
    c, gc = run(8)
    assert (a == b).all()
    assert torch.equal(ga, gb)
    assert not torch.equal(a["observation"], c["observation"])  # noise and goals depend on the seed


@pytest.mark.parametrize("backend", BACKENDS)
def test_partial_reset_leaves_other_robots_untouched(backend):
    env = make(backend, stage="1", num_robots=4, lidar_noise=False)
    td = env.reset()
    action = torch.tensor([[1.0, 0.3]] * 4)
    for _ in range(5):
        td = env.step(td.set("action", action))["next"]
    poses, goals, steps = env.poses(), env.goals, env.step_counts
    mask = torch.tensor([[False], [True], [False], [False]])
    out = env.reset(td.clone().set("_reset", mask))
    keep = torch.tensor([0, 2, 3])
    assert torch.equal(env.poses()[keep], poses[keep])
    assert torch.equal(env.goals[keep], goals[keep])
    assert torch.equal(env.step_counts[keep], steps[keep])
    assert torch.equal(out["observation"][keep], td["observation"][keep])
    assert env.step_counts[1] == 0
    assert torch.allclose(env.poses()[1], torch.tensor(env.stage.start_pose, dtype=torch.float64))
    assert not torch.equal(env.goals[1], goals[1])
    assert (out["prev_action"][1] == 0).all()
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("timeout", ["truncate", "terminate"])
def test_timeout_is_truncated_unless_asked(backend, timeout):
    env = make(backend, stage="1", num_robots=2, max_steps=4, timeout=timeout)
    td = env.reset()
    env.set_goals(torch.arange(2), torch.tensor([[1.9, 1.9], [-1.9, 1.9]]))
    still = torch.zeros(2, 2)  # standing still never reaches the goal nor hits a wall
    for step in range(4):
        nxt = env.step(td.set("action", still))["next"]
        td = nxt
        if step < 3:
            assert not nxt["done"].any()
    assert nxt["timeout"].all() and nxt["done"].all()
    assert torch.equal(nxt["reward"], torch.full((2, 1), -10.0))
    if timeout == "truncate":
        assert nxt["truncated"].all() and not nxt["terminated"].any()
    else:
        assert nxt["terminated"].all() and not nxt["truncated"].any()
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_driving_into_a_wall_is_a_collision(backend):
    # Stage 1 starts at (0, 0) facing +x; the wall's inner face is at x = 2.35. Full speed: 0.033 m per step.
    env = make(backend, stage="1", num_robots=1, lidar_noise=False, max_steps=300)
    td = env.reset()
    env.set_goals(torch.arange(1), torch.tensor([[-1.9, -1.9]]))
    for _ in range(200):
        nxt = env.step(td.set("action", torch.tensor([[1.0, 0.0]])))["next"]
        td = nxt
        if nxt["done"].any():
            break
    assert nxt["collision"].all() and nxt["terminated"].all() and not nxt["truncated"].any()
    assert nxt["reward"].item() == -10.0
    # The LIDAR origin is 0.032 m behind base_footprint: collision fires once it is within 0.2 m of the face.
    x = env.poses()[0, 0].item()
    threshold = 2.35 - 0.2 + 0.032
    assert threshold < x <= threshold + 0.22 * 0.15 + 1e-9
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_goal_under_the_robot_is_a_success(backend):
    env = make(backend, stage="1", num_robots=2)
    td = env.reset()
    env.set_goals(torch.arange(2), torch.tensor([[0.1, 0.0], [1.5, 1.5]]))
    nxt = env.step(td.set("action", torch.zeros(2, 2)))["next"]
    assert nxt["success"][0].item() and nxt["terminated"][0].item() and nxt["reward"][0].item() == 100.0
    assert not nxt["done"][1].item() and nxt["reward"][1].item() == 0.0
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("timeout", ["truncate", "terminate"])
def test_outcomes_follow_the_studys_order_goal_collision_timeout(backend, timeout):
    # Every robot reaches the step limit on this step; robots 0 and 1 stand with their LIDAR 0.13 m from stage 1's
    # east wall (a collision) and robot 0's goal is 0.05 m away: the goal wins over the collision and the timeout,
    # the collision over the timeout, and only robot 2 times out.
    env = make(backend, stage="1", num_robots=3, max_steps=1, lidar_noise=False, timeout=timeout)
    td = env.reset()
    env.sim.set_poses(torch.tensor([0, 1]), torch.tensor([[2.25, 0.0, 0.0], [2.25, 0.0, 0.0]], dtype=torch.float64))
    env.set_goals(torch.arange(3), torch.tensor([[2.2, 0.0], [-1.5, -1.5], [1.5, 1.5]]))
    nxt = env.step(td.set("action", torch.zeros(3, 2)))["next"]
    flags = {key: nxt[key].flatten().tolist() for key in ("success", "collision", "timeout", "terminated",
                                                           "truncated", "done")}
    timeout_terminates = timeout == "terminate"
    assert flags == {"success": [True, False, False], "collision": [False, True, False],
                     "timeout": [False, False, True], "terminated": [True, True, timeout_terminates],
                     "truncated": [False, False, not timeout_terminates], "done": [True, True, True]}
    assert nxt["reward"].flatten().tolist() == [100.0, -10.0, -10.0]
    assert nxt["reward"].dtype == torch.float32 and nxt["reward"].shape == (3, 1)
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_straight_drive_moves_v_times_control_period(backend):
    env = make(backend, stage="1", num_robots=1, lidar_noise=False)
    td = env.reset()
    env.set_goals(torch.arange(1), torch.tensor([[-1.9, 1.9]]))
    env.step(td.set("action", torch.tensor([[0.5, 0.0]])))
    assert env.poses()[0, 0].item() == pytest.approx(0.5 * 0.22 * 0.15, abs=1e-9)
    env.close()


def test_observation_layout_and_normalisation():
    env = make("pybullet", stage="1", num_robots=1, lidar_noise=False, beams=10)
    td = env.reset()
    env.set_goals(torch.arange(1), torch.tensor([[0.0, 1.0]]))  # 1 m to the left of the start (facing +x)
    nxt = env.step(td.set("action", torch.tensor([[0.0, 0.5]])))["next"]
    dist, angle = nxt["goal"][0].tolist()
    yaw = 0.5 * 2.84 * 0.15
    assert dist == pytest.approx(1.0 / env.stage.diagonal, abs=1e-6)
    assert angle == pytest.approx((math.pi / 2 - yaw) / math.pi, abs=1e-6)
    assert nxt["prev_action"][0].tolist() == pytest.approx([0.0, 0.5])
    assert torch.equal(nxt["observation"], torch.cat([nxt["lidar"], nxt["goal"], nxt["prev_action"]], -1))
    # Beam 0 points along the heading from the LIDAR origin 0.032 m behind the centre; the wall face is x = 2.35.
    expected = (2.35 + 0.032 * math.cos(yaw)) / math.cos(yaw)
    assert nxt["lidar"][0, 0].item() * 3.5 == pytest.approx(expected, abs=2e-3)
    tanh = make("pybullet", stage="1", num_robots=1, lidar_noise=False, normalization="tanh")
    t = tanh.reset()
    assert t["goal"][0, 0].item() == pytest.approx(math.tanh(torch.linalg.vector_norm(tanh.goals[0]).item()), abs=1e-6)
    env.close()
    tanh.close()


def test_lidar_noise_is_gaussian_with_the_configured_sigma():
    env = make("pybullet", stage="1", num_robots=8, beams=360, lidar_noise_std=0.01)
    clean = make("pybullet", stage="1", num_robots=8, beams=360, lidar_noise=False)
    diffs = []
    for _ in range(3):
        diffs.append((env.reset()["lidar"] - clean.reset()["lidar"]) * 3.5)
    d = torch.cat(diffs).flatten()
    assert abs(d.mean().item()) < 1e-3
    assert d.std().item() == pytest.approx(0.01, rel=0.1)
    env.close()
    clean.close()


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"env.stage.*1, 2, 3, 4, 5, 6"):
        TurtleBot3NavEnv(stage="7")
    with pytest.raises(ValueError, match=r"env.beams.*10, 360"):
        TurtleBot3NavEnv(beams=24)
    with pytest.raises(ValueError, match=r"env.motion"):
        TurtleBot3NavEnv(motion="teleport")
    with pytest.raises(ValueError, match=r"env.backend"):
        TurtleBot3NavEnv(backend="gazebo")
    with pytest.raises(ValueError, match=r"unknown option"):
        TurtleBot3NavEnv(stages="1")
    env = make("pybullet", num_robots=2)
    td = env.reset()
    with pytest.raises(ValueError, match=r"action: NaN"):
        env.step(td.clone().set("action", torch.tensor([[float("nan"), 0.0], [0.0, 0.0]])))
    with pytest.raises(ValueError, match=r"action: expected shape"):
        env._step(td.clone().set("action", torch.zeros(2, 3)))
    # Out-of-range actions are clipped to the spec.
    nxt = env.step(td.clone().set("action", torch.tensor([[5.0, -7.0], [-1.0, 0.0]])))["next"]
    assert nxt["prev_action"].tolist() == [[1.0, -1.0], [0.0, 0.0]]
    env.close()


def test_config_dataclass_accepts_mappings():
    env = TurtleBot3NavEnv({"stage": "stage2", "num_robots": 1, "beams": 10}, seed=0)
    assert env.stage.key == "2" and isinstance(env.config, NavEnvConfig)
    env.close()


def test_render_draws_the_stage():
    env = make("pybullet", stage="2", num_robots=1)
    env.reset()
    img = env.render()
    assert img.shape == (480, 480, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 4  # walls, obstacles, robot, goal, rays
    env.close()


def test_gymnasium_registration_passes_the_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("tb3nav/Stage1-v0", beams=10)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs["observation"].shape == (14,)
    obs2, _ = env.reset(seed=3)
    assert np.array_equal(obs["observation"], obs2["observation"])
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert set(info) == {"success", "collision", "timeout"}
    env.close()


def test_torchrl_gymenv_wraps_the_registration():
    from torchrl.envs import GymEnv

    env = GymEnv("tb3nav/Stage2-v0", beams=10)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "observation"].shape[-1] == 14
    env.close()


def test_real_time_mode_paces_steps_to_the_control_period():
    import time

    env = make("tensor", stage="1", num_robots=2, real_time=True)
    td = env.reset()
    still = torch.zeros(2, 2)
    start = time.perf_counter()
    for _ in range(4):
        td = env.step(td.set("action", still))["next"]
    elapsed = time.perf_counter() - start
    # The first step starts the clock; the next three each wait for the 0.15 s period (6.67 Hz, the study's loop).
    assert 3 * 0.15 - 0.01 <= elapsed < 4 * 0.15 + 0.2
    env.close()


def test_torchrl_parallel_env_runs_one_env_per_process():
    """Several processes are TorchRL's own ParallelEnv over make_env: its first worker, seeded as a single env,
    steps exactly like one."""
    from functools import partial

    from torchrl.envs import ParallelEnv

    cfg = NavEnvConfig(stage="2", num_robots=2, beams=10, backend="tensor")
    env = ParallelEnv(2, partial(make_env, cfg))
    env.set_seed(5)
    twin = make_env(cfg, seed=5)  # worker 0's twin
    try:
        td, twin_td = env.reset(), twin.reset()
        assert tuple(env.batch_size) == (2, 2)
        assert torch.equal(td["observation"][0], twin_td["observation"])
        gen = torch.Generator().manual_seed(0)
        for _ in range(4):
            action = torch.rand(2, 2, 2, generator=gen) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
            td["action"], twin_td["action"] = action, action[0].clone()
            out, td = env.step_and_maybe_reset(td)
            twin_out, twin_td = twin.step_and_maybe_reset(twin_td)
            assert torch.equal(out["next", "observation"][0], twin_out["next", "observation"])
            assert torch.equal(out["next", "reward"][0], twin_out["next", "reward"])
    finally:
        env.close()
        twin.close()


@pytest.mark.parametrize("stage", known_stages())
@pytest.mark.parametrize("backend", ["pybullet", "tensor"])
def test_the_first_observation_of_every_episode_is_the_scan_at_the_start_pose(stage, backend):
    # Resets reuse one scan of the start pose cast when the env is built (every episode starts there): it must be the
    # scan a robot standing there reads, walls included, after a full reset and after a partial one.
    env = make(backend, stage=stage, num_robots=2, beams=360, lidar_noise=False)
    try:
        td = env.reset()
        fresh = env.sim.scan()  # the robots stand at the start pose now
        assert (fresh < 3.5).sum() > 20, "the start pose sees walls"
        torch.testing.assert_close(td["lidar"] * 3.5, fresh, rtol=0, atol=1e-5)
        td["action"] = torch.tensor([[1.0, 0.3], [1.0, -0.3]])
        _, td = env.step_and_maybe_reset(td)
        partial = td.clone().set("_reset", torch.tensor([[True], [False]]))
        out = env.reset(partial)
        torch.testing.assert_close(out["lidar"][0] * 3.5, fresh[0], rtol=0, atol=1e-5)
        assert not torch.allclose(out["lidar"][1] * 3.5, fresh[1], atol=1e-3)  # robot 1 has moved on
    finally:
        env.close()
