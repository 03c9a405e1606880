"""Evaluation counts exactly N episodes, per-robot quotas (no bias toward short episodes), outcomes right."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tb3nav.envs.render import save_gif
from tb3nav.platform.evaluation import evaluate_policy, robot_quotas
from tb3nav.platform.loop import finish_env_stack, make_env_stack
from tb3nav.platform.algorithm import Algorithm


class ScriptedOutcomeEnv(EnvBase):
    """Robot i's episodes always last ``LENGTHS[i]`` steps and end with ``OUTCOMES[i]``."""

    LENGTHS = (2, 5, 7)
    OUTCOMES = ("collision", "success", "timeout")

    def __init__(self, options=None, seed=None):
        n = len(self.LENGTHS)
        super().__init__(batch_size=torch.Size([n]))
        flag = lambda: Categorical(2, (n, 1), dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(observation=Unbounded((n, 3)), success=flag(), collision=flag(),
                                          timeout=flag(), shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, (n, 2))
        self.reward_spec = Unbounded((n, 1))
        self.full_done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,))
        self.t = torch.zeros(n, dtype=torch.long)
        self.lengths = torch.tensor(self.LENGTHS)

    def _set_seed(self, seed):
        pass

    def _flags(self, end):
        out = {}
        for key in ("success", "collision", "timeout"):
            mask = torch.tensor([o == key for o in self.OUTCOMES])
            out[key] = (end & mask).unsqueeze(-1)
        return out

    def _reset(self, td):
        mask = torch.ones(self.batch_size, dtype=torch.bool) if td is None or "_reset" not in td.keys() \
            else td["_reset"].squeeze(-1)
        self.t[mask] = 0
        z = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=torch.zeros(*self.batch_size, 3), done=z, terminated=z.clone(),
                          truncated=z.clone(), **self._flags(z.squeeze(-1)), batch_size=self.batch_size)

    def _step(self, td):
        self.t += 1
        end = self.t >= self.lengths
        flags = self._flags(end)
        timeout = flags["timeout"]
        return TensorDict(observation=torch.zeros(*self.batch_size, 3), reward=flags["success"].float(),
                          done=end.unsqueeze(-1), terminated=end.unsqueeze(-1) & ~timeout, truncated=timeout,
                          **flags, batch_size=self.batch_size)


class _NoAlgo(Algorithm):
    """Only env_transforms() is used by finish_env_stack."""

    make_replay_buffer = collect_policy = eval_policy = update = state_dict = load_state_dict = None


def _constant_policy(action):
    return TensorDictModule(lambda obs: torch.as_tensor(action, dtype=torch.float32).expand(obs.shape[0], 2),
                            in_keys=["observation"], out_keys=["action"])


def test_robot_quotas_split_evenly():
    assert robot_quotas(7, 3) == [3, 2, 2]
    assert robot_quotas(100, 8) == [13] * 4 + [12] * 4
    assert sum(robot_quotas(5, 8)) == 5
    with pytest.raises(ValueError, match="episodes"):
        robot_quotas(0, 4)


@pytest.mark.parametrize("episodes", [1, 7, 30])
def test_counts_exactly_n_episodes_with_per_robot_quotas(episodes):
    env = finish_env_stack(make_env_stack({}, seed=0, env_factory=ScriptedOutcomeEnv), _NoAlgo.__new__(_NoAlgo))
    result = evaluate_policy(env, _constant_policy([0.0, 0.0]), episodes)
    quotas = robot_quotas(episodes, 3)
    summary = result.summary()
    assert summary["episodes"] == len(result.episodes) == episodes
    # robot 0 collides every 2 steps, robot 1 succeeds after 5, robot 2 times out after 7: each counts its quota
    assert summary["collision_rate"] == pytest.approx(quotas[0] / episodes)
    assert summary["success_rate"] == pytest.approx(quotas[1] / episodes)
    assert summary["timeout_rate"] == pytest.approx(quotas[2] / episodes)
    for record in result.episodes:
        assert record.outcome == ScriptedOutcomeEnv.OUTCOMES[record.robot]
        assert record.length == ScriptedOutcomeEnv.LENGTHS[record.robot]
    if quotas[1]:
        assert summary["mean_steps_success"] == 5
    # taking the first `episodes` ends instead would over-count the short (collision) episodes
    assert summary["collision_rate"] < 0.5 or episodes == 1


def test_standing_still_on_stage1_times_out_every_episode(tmp_path):
    env_cfg = {"stage": "1", "num_robots": 3, "backend": "tensor", "max_steps": 25}
    env = finish_env_stack(make_env_stack(env_cfg, seed=0), _NoAlgo.__new__(_NoAlgo))
    frames = []
    result = evaluate_policy(env, _constant_policy([0.0, 0.0]), 5, frames=frames, max_frames=10)
    summary = result.summary()
    assert summary == {**summary, "episodes": 5, "timeout_rate": 1.0, "success_rate": 0.0, "collision_rate": 0.0,
                       "mean_steps_success": None, "mean_length": 25.0, "mean_return": -10.0}
    assert len(frames) == 10 and frames[0].dtype.name == "uint8" and frames[0].shape[-1] == 3
    gif = save_gif(frames, tmp_path / "eval.gif")
    assert gif.read_bytes()[:6] == b"GIF89a"
    csv_path, json_path = result.write(tmp_path / "eval", extra={"env_steps": 0})
    assert csv_path.read_text().splitlines()[0] == "robot,outcome,length,episode_return,end_step"
    assert len(csv_path.read_text().splitlines()) == 6
    data = json.loads(json_path.read_text())
    assert data["timeout_rate"] == 1.0 and len(data["per_episode"]) == 5


def test_driving_straight_at_a_wall_collides():
    # Full speed straight ahead from the start pose: within 400 steps (13 m) every episode ends on a wall or, when
    # the goal happens to lie on the way, at the goal; never by timeout. The flags and returns must agree.
    env_cfg = {"stage": "1", "num_robots": 2, "backend": "tensor", "max_steps": 400}
    env = finish_env_stack(make_env_stack(env_cfg, seed=1), _NoAlgo.__new__(_NoAlgo))
    result = evaluate_policy(env, _constant_policy([1.0, 0.0]), 4)
    outcomes = {r.outcome for r in result.episodes}
    assert outcomes <= {"collision", "success"} and "collision" in outcomes
    assert all(r.episode_return == (100.0 if r.outcome == "success" else -10.0) for r in result.episodes)
