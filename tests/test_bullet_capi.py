"""Bullet's batch ray cast through its C API (tb3nav.envs.bullet_capi) against pybullet's own rayTestBatch."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
import torch

from tb3nav.envs import bullet_capi
from tb3nav.envs.bullet_capi import BulletCClient, capi_unavailable_reason
from tb3nav.envs.nav_env import NavEnvConfig, make_env
from tb3nav.envs.pybullet_sim import _RAY_MASK, PyBulletSimulator
from tb3nav.envs.simulator import beam_angles
from tb3nav.envs.stages import known_stages, load_stage

needs_capi = pytest.mark.skipif(capi_unavailable_reason() is not None, reason=f"{capi_unavailable_reason()}")


def _random_free_poses(stage_key: str, n: int, seed: int) -> torch.Tensor:
    """Poses anywhere in the arena (some inside obstacles: the rays must agree there too)."""
    gen = torch.Generator().manual_seed(seed)
    x0, x1, y0, y1 = load_stage(stage_key).interior
    u = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return torch.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1], (u[:, 2] * 2 - 1) * math.pi], dim=-1)


@needs_capi
@pytest.mark.parametrize("stage_key", known_stages())
@pytest.mark.parametrize("motion", ["kinematic", "dynamic"])
def test_scans_equal_raytestbatch_bit_for_bit(stage_key, motion):
    poses = _random_free_poses(stage_key, 5, seed=int(stage_key))
    scans = {}
    for api in ("c", "python"):
        sim = PyBulletSimulator(load_stage(stage_key), 5, beam_angles(360)[0], motion=motion, ray_api=api)
        try:
            assert sim.ray_api == api
            sim.set_poses(torch.arange(5), poses)
            scans[api] = sim.scan()
        finally:
            sim.close()
    assert torch.equal(scans["c"], scans["python"])
    assert (scans["c"] < 3.5).any()


@needs_capi
@pytest.mark.parametrize("threads", [1, 0, 2])
def test_caster_matches_raytestbatch_fractions_and_mask(threads):
    sim = PyBulletSimulator(load_stage("6"), 3, beam_angles(360)[0])
    try:
        sim.set_poses(torch.arange(3), _random_free_poses("6", 3, seed=7))
        angle = np.linspace(0.0, 2 * np.pi, 1500, endpoint=False)
        start = np.repeat(sim._offsets, 500, axis=0)
        ray_from = np.column_stack([start + 0.12 * np.c_[np.cos(angle), np.sin(angle)], np.full(1500, 0.18)])
        ray_to = np.column_stack([start + 3.5 * np.c_[np.cos(angle), np.sin(angle)], np.full(1500, 0.18)])
        for mask in (-1, _RAY_MASK):
            caster = BulletCClient(sim._client, mask)
            got = caster.cast(ray_from, ray_to, threads)  # the first cast also checks itself against rayTestBatch
            again = caster.cast(ray_from, ray_to, threads)
            ref = p.rayTestBatch(ray_from, ray_to, numThreads=threads, collisionFilterMask=mask,
                                 physicsClientId=sim._client)
            assert np.array_equal(got, [h[2] for h in ref]) and np.array_equal(got, again)
            assert 0.0 < got.min() and (got < 1.0).mean() > 0.5  # mostly hits, at real fractions
    finally:
        sim.close()


@needs_capi
def test_caster_rejects_bad_batches_and_a_closed_client():
    client = p.connect(p.DIRECT)
    caster = BulletCClient(client)
    rays = np.zeros((4, 3))
    with pytest.raises(ValueError, match="ray_from/ray_to"):
        caster.cast(rays, np.zeros((3, 3)), 1)
    with pytest.raises(ValueError, match="ray_from/ray_to"):
        caster.cast(np.zeros((16_384, 3)), np.ones((16_384, 3)), 1)  # rayTestBatch fails silently here
    out = caster.cast(rays, rays + [1.0, 0.0, 0.0], 1)
    assert np.array_equal(out, np.ones(4))  # empty world: nothing hit
    p.disconnect(physicsClientId=client)
    with pytest.raises(RuntimeError, match="disconnected"):
        caster.cast(rays, rays + 1.0, 1)
    reused = p.connect(p.DIRECT)  # pybullet hands out the lowest free id, often this one: still refused
    try:
        with pytest.raises(RuntimeError, match="disconnected"):
            caster.step_simulation()
        assert np.array_equal(BulletCClient(reused).cast(rays, rays + [1.0, 0.0, 0.0], 1), np.ones(4))
    finally:
        p.disconnect(physicsClientId=reused)
    with pytest.raises(ValueError, match="not connected"):
        BulletCClient(client)
    with pytest.raises(ValueError, match="client_id"):
        BulletCClient(5000)


def test_ray_api_is_validated_and_falls_back_where_the_c_api_is_unreachable(monkeypatch):
    with pytest.raises(ValueError, match="env.ray_api"):
        NavEnvConfig(ray_api="fast").validate()
    with pytest.raises(ValueError, match="env.ray_api"):
        PyBulletSimulator(load_stage("1"), 1, beam_angles(10)[0], ray_api="cuda")
    reference = PyBulletSimulator(load_stage("1"), 2, beam_angles(10)[0], ray_api="python")
    expected = reference.scan()
    reference.close()
    monkeypatch.setattr(bullet_capi, "_capi", lambda: "pretend: a stripped build")
    with pytest.raises(ValueError, match="env.ray_api: 'c' cannot reach Bullet's C API here .*stripped"):
        PyBulletSimulator(load_stage("1"), 2, beam_angles(10)[0], ray_api="c")
    with pytest.warns(RuntimeWarning, match="rayTestBatch"):
        sim = PyBulletSimulator(load_stage("1"), 2, beam_angles(10)[0])  # auto
    try:
        assert sim.ray_api == "python" and torch.equal(sim.scan(), expected)
    finally:
        sim.close()


@needs_capi
def test_env_steps_identically_through_either_ray_api():
    cfg = NavEnvConfig(stage="4", num_robots=4, beams=360, max_steps=20)
    outs = []
    for api in ("c", "python"):
        env = make_env(cfg, ray_api=api, seed=3)
        torch.manual_seed(0)
        td, rows = env.reset(), []
        for _ in range(25):
            td["action"] = env.action_spec.rand()
            nxt, td = env.step_and_maybe_reset(td)
            rows.append(nxt["next", "observation"].clone())
        env.close()
        outs.append(torch.stack(rows))
    assert torch.equal(outs[0], outs[1])


@needs_capi
def test_physics_steps_through_the_c_api_equal_stepsimulation():
    from conftest import random_body_velocities

    sims = {api: PyBulletSimulator(load_stage("6"), 3, beam_angles(10)[0], motion="dynamic", ray_api=api)
            for api in ("c", "python")}
    try:
        gen = torch.Generator().manual_seed(4)
        for _ in range(6):
            linear, angular = random_body_velocities(3, gen)
            for sim in sims.values():
                sim.advance(linear, angular, 0.15)
            assert torch.equal(sims["c"].poses(), sims["python"].poses())
            assert torch.equal(sims["c"].scan(), sims["python"].scan())
    finally:
        for sim in sims.values():
            sim.close()


def test_sim_threads_needs_the_c_api_and_one_kind_of_split():
    with pytest.raises(ValueError, match="env.sim_threads: threads run side by side only through Bullet's C API"):
        NavEnvConfig(num_robots=4, sim_threads=2, ray_api="python").validate()
    with pytest.raises(ValueError, match="cannot be combined"):
        NavEnvConfig(num_robots=4, sim_threads=2, sim_processes=2).validate()


def test_threaded_simulator_refuses_to_run_without_the_c_api(monkeypatch):
    from tb3nav.envs.threaded_sim import ThreadedSimulator

    monkeypatch.setattr(bullet_capi, "_capi", lambda: "pretend: a stripped build")
    with pytest.raises(ValueError, match="env.sim_threads: threads run side by side only through Bullet's C API"):
        ThreadedSimulator(load_stage("1"), 2, beam_angles(10)[0], threads=2)
    with pytest.raises(ValueError, match="env.sim_threads"):
        ThreadedSimulator(load_stage("1"), 1, beam_angles(10)[0], threads=2)
