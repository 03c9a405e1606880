"""The observation pipeline (tb3nav.envs.observation): the env's observations come out of it, and it scripts and
exports as a deployed policy needs."""

from __future__ import annotations

import math

import pytest
import torch

from tb3nav.envs.nav_env import TurtleBot3NavEnv
from tb3nav.envs.observation import ObservationPipeline, goal_polar


@pytest.mark.parametrize("normalization", ["scaled", "tanh"])
def test_env_observation_is_the_pipeline_of_its_raw_state(normalization):
    env = TurtleBot3NavEnv(stage="4", num_robots=3, beams=10, normalization=normalization, seed=1)
    pipeline = ObservationPipeline.for_stage("4", normalization)
    td = env.reset()
    for _ in range(5):
        td["action"] = env.action_spec.rand()
        td = env.step(td)["next"]
        raw = (env.observed_ranges(), goal_polar(env.poses(), env.goals), td["prev_action"])
        if normalization == "tanh":  # the raw previous action is what tanh saw
            raw = (*raw[:2], torch.atanh(td["prev_action"]))
        torch.testing.assert_close(pipeline(*raw), td["observation"], rtol=0, atol=1e-6)
    env.close()


def test_no_hit_and_out_of_range_readings_are_clipped():
    pipeline = ObservationPipeline.for_stage("1")
    ranges = torch.tensor([[float("inf"), float("nan"), 0.0, 10.0, 1.75]])
    obs = pipeline(ranges, torch.tensor([[0.0, 0.0]]), torch.zeros(1, 2))
    rmin, rmax = pipeline.range_min, pipeline.range_max
    torch.testing.assert_close(obs[0, :5], torch.tensor([1.0, 1.0, rmin / rmax, 1.0, 0.5]))


def test_goal_is_scaled_into_its_box():
    pipeline = ObservationPipeline(normalization="scaled", range_min=0.12, range_max=3.5, goal_distance_scale=4.0)
    obs = pipeline(torch.full((2, 1), 3.5), torch.tensor([[2.0, math.pi / 2], [9.0, -math.pi]]), torch.zeros(2, 2))
    torch.testing.assert_close(obs[:, 1:3], torch.tensor([[0.5, 0.5], [1.0, -1.0]]))


def test_bad_normalization_names_the_field():
    with pytest.raises(ValueError, match="env.normalization: 'x' is not one of 'scaled', 'tanh'"):
        ObservationPipeline("x", 0.12, 3.5, 1.0)


@pytest.mark.parametrize("normalization", ["scaled", "tanh"])
def test_scripts_and_exports_to_the_same_values(normalization):
    pipeline = ObservationPipeline.for_stage("6", normalization)
    gen = torch.Generator().manual_seed(0)
    inputs = (4 * torch.rand(5, 360, generator=gen), torch.rand(5, 2, generator=gen), torch.rand(5, 2, generator=gen))
    expected = pipeline(*inputs)
    torch.testing.assert_close(torch.jit.script(pipeline)(*inputs), expected, rtol=0, atol=0)
    exported = torch.export.export(pipeline, inputs)
    torch.testing.assert_close(exported.module()(*inputs), expected, rtol=0, atol=0)
