"""DreamerV3 on the platform interface (tb3nav.modules.dreamer): shapes from specs, parameter counts, replay,
learning on a fixed batch, imagination, gradient isolation, per-robot recurrent state, exploration modes, state
dicts, configs."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import TruncatedNormal
from torchrl.modules.distributions.utils import has_analytic_entropy

from tb3nav.modules.dreamer import STORED_KEYS, DreamerV3, DreamerV3Config, build_dreamerv3, coerce_config
from tb3nav.modules.world_model import TanhLocTruncatedNormal
from tb3nav.platform.algorithm import Algorithm

torch.set_num_threads(1)

ALGO_CONF = Path(__file__).resolve().parents[1] / "conf" / "algo"
STUDY_PARAMS = {10: 4_163_089, 360: 4_521_839}
# the table in tb3nav.modules.dreamer's docstring
_SHARED = {"rssm": 824_576, "heads": 461_056, "actor": 198_660, "critic": 263_167}
STUDY_PRESET_COUNTS = {10: {"encoder": 1_060_864, "decoder": 1_323_022, **_SHARED},
                       360: {"encoder": 1_240_064, "decoder": 1_502_572, **_SHARED}}


def debug_config(**overrides) -> DreamerV3Config:
    """The study preset with conf/algo/dreamerv3.yaml's ``debug`` preset applied (what the tests run)."""
    raw = OmegaConf.to_container(OmegaConf.load(ALGO_CONF / "dreamerv3.yaml"))
    raw.pop("defaults")
    raw.update(raw.pop("presets")["debug"])
    raw.update(overrides)
    return coerce_config(raw)


class TinyNavEnv(EnvBase):
    """A batched stand-in with the LIDAR env's key layout: N robots drive along a line towards x = 1.

    observation [N, beams + 4] (smooth "scan" of x, goal (distance, 0), previous action), action [N, 2] in
    [0, 1] x [-1, 1], reward [N, 1] (progress x 10, +10 at the goal), done/terminated/truncated [N, 1] (goal:
    terminated, ``episode_length`` steps: truncated). ``tag_streams`` writes (global step / 1000, robot id) into the
    first two scan features so that tests can check where replayed slices come from.
    """

    def __init__(self, num_robots: int = 4, beams: int = 10, episode_length: int = 12, tag_streams: bool = False,
                 seed: int = 0):
        super().__init__(batch_size=[num_robots])
        n = num_robots
        self.beams, self.episode_length, self.tag_streams = beams, episode_length, tag_streams
        self.observation_spec = Composite(observation=Unbounded((n, beams + 4)), shape=(n,))
        self.action_spec = Bounded(torch.tensor([0.0, -1.0]).expand(n, 2), torch.tensor([1.0, 1.0]).expand(n, 2),
                                   (n, 2))
        self.reward_spec = Unbounded((n, 1))
        flag = lambda: Categorical(2, (n, 1), dtype=torch.bool)  # noqa: E731
        self.full_done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,))
        self._rng = torch.Generator().manual_seed(seed)
        self._x, self._t = torch.zeros(n), torch.zeros(n, dtype=torch.long)
        self._tick, self._prev = torch.zeros(n), torch.zeros(n, 2)
        self._phase = torch.linspace(0, 3.0, beams)

    def _observation(self) -> torch.Tensor:
        scan = 0.5 + 0.4 * torch.sin(4.0 * self._x[:, None] + self._phase)
        if self.tag_streams:
            scan[:, 0], scan[:, 1] = self._tick / 1000.0, torch.arange(self.batch_size[0], dtype=torch.float32)
        goal = torch.stack([1.0 - self._x, torch.zeros_like(self._x)], -1)
        return torch.cat([scan, goal, self._prev], -1)

    def _flags(self, terminated=None, truncated=None):
        n = self.batch_size[0]
        terminated = torch.zeros(n, 1, dtype=torch.bool) if terminated is None else terminated
        truncated = torch.zeros(n, 1, dtype=torch.bool) if truncated is None else truncated
        return {"done": terminated | truncated, "terminated": terminated, "truncated": truncated}

    def _reset(self, tensordict=None, **kwargs):
        n = self.batch_size[0]
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n)
        self._x[mask] = 0.3 * torch.rand(int(mask.sum()), generator=self._rng)
        self._t[mask] = 0
        self._prev[mask] = 0.0
        return TensorDict({"observation": self._observation(), **self._flags()}, self.batch_size)

    def _step(self, tensordict):
        action = tensordict["action"].clamp(torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0]))
        x_new = (self._x + 0.1 * action[:, 0] - 0.02 * action[:, 1].abs()).clamp_min(0.0)
        terminated = (x_new >= 1.0).unsqueeze(-1)
        reward = 10.0 * (x_new - self._x).unsqueeze(-1) + 10.0 * terminated.float()
        self._x, self._prev = x_new, action
        self._t += 1
        self._tick += 1
        truncated = (self._t >= self.episode_length).unsqueeze(-1) & ~terminated
        return TensorDict({"observation": self._observation(), "reward": reward,
                           **self._flags(terminated, truncated)}, self.batch_size)

    def _set_seed(self, seed):
        self._rng.manual_seed(int(seed) if seed is not None else 0)


class Collection:
    """What the loop's collector does: step the transformed env with the collect policy, reset finished robots,
    and hand out ``[N, T]`` batches that continue where the last one stopped."""

    def __init__(self, algo: DreamerV3, env: EnvBase):
        self.algo, self.env = algo, TransformedEnv(env, Compose(*algo.env_transforms()))
        self.td = self.env.reset()

    def batch(self, steps: int) -> TensorDict:
        out = []
        with torch.no_grad():
            for _ in range(steps):
                data, self.td = self.env.step_and_maybe_reset(self.algo.collect_policy(self.td))
                out.append(data)
        return torch.stack(out, 1)


def collect(algo: DreamerV3, env: EnvBase, steps: int) -> TensorDict:
    return Collection(algo, env).batch(steps)


@pytest.fixture(scope="module")
def fixed_batch():
    torch.manual_seed(0)
    algo = DreamerV3(debug_config(), obs_dim=14, action_spec=TinyNavEnv(2).action_spec_unbatched, num_robots=4)
    buffer = algo.make_replay_buffer()
    buffer.extend(collect(algo, TinyNavEnv(4, episode_length=12), 40))
    return buffer.sample()


def make_algo(env: EnvBase | None = None, **overrides) -> DreamerV3:
    return build_dreamerv3(debug_config(**overrides), env if env is not None else TinyNavEnv())


# ------------------------------------------------------------------------------------------------------- build
def test_is_an_algorithm_and_ratio_and_prefill_follow_the_config():
    algo = make_algo(TinyNavEnv(num_robots=8))
    assert isinstance(algo, Algorithm)
    cfg = debug_config()
    assert algo.updates_per_env_step == pytest.approx(cfg.train_ratio / (cfg.batch_size * cfg.seq_len))
    # every robot's stream must hold one slice before the first update
    assert algo.prefill_steps == max(cfg.prefill_steps, 8 * cfg.seq_len)
    study = DreamerV3Config()
    assert study.train_ratio / (study.batch_size * study.seq_len) == 0.5


@pytest.mark.parametrize("beams", [10, 360])
def test_shapes_come_from_the_specs(beams):
    algo = make_algo(TinyNavEnv(num_robots=3, beams=beams))
    assert algo.parts.encoder.model[0].in_features == beams + 4
    assert algo.parts.decoder.model[-1].out_features == beams + 4
    batch = collect(algo, TinyNavEnv(num_robots=3, beams=beams), 5)
    assert batch.batch_size == (3, 5)
    assert batch["action"].shape == (3, 5, 2)
    assert batch["state"].shape == (3, 5, algo.sizes.stoch * algo.sizes.classes)
    assert batch["belief"].shape == (3, 5, algo.sizes.deter)
    low, high = torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0])
    assert (batch["action"] >= low).all() and (batch["action"] <= high).all()


@pytest.mark.parametrize("beams", [10, 360])
def test_study_preset_parameter_counts(beams):
    algo = DreamerV3(DreamerV3Config(), obs_dim=beams + 4, action_spec=TinyNavEnv(1).action_spec_unbatched)
    counts = algo.num_parameters()
    assert set(counts) == {"total", "encoder", "rssm", "decoder", "heads", "actor", "critic"}
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert abs(counts["total"] - STUDY_PARAMS[beams]) / STUDY_PARAMS[beams] < 0.10
    assert counts == {**STUDY_PRESET_COUNTS[beams], "total": sum(STUDY_PRESET_COUNTS[beams].values())}  # docstring
    trainable = sum(p.numel() for p in algo.loss.parameters() if p.requires_grad)
    assert counts["total"] == trainable  # the slow critic is not trainable and not counted


def test_beam_dependent_parameters_match_the_study_exactly():
    spec = TinyNavEnv(1).action_spec_unbatched
    total = {b: DreamerV3(DreamerV3Config(), obs_dim=b + 4, action_spec=spec).num_parameters()["total"]
             for b in (10, 360)}
    assert total[360] - total[10] == STUDY_PARAMS[360] - STUDY_PARAMS[10] == 358_750


def test_builds_from_the_real_env():
    from tb3nav.envs.nav_env import TurtleBot3NavEnv

    env = TurtleBot3NavEnv(num_robots=2, beams=10, backend="tensor", seed=0)
    algo = build_dreamerv3(debug_config(), env)
    batch = collect(algo, env, algo.cfg.seq_len + 2)
    buffer = algo.make_replay_buffer()
    buffer.extend(batch)
    metrics = algo.update(buffer.sample())
    assert all(torch.isfinite(torch.tensor(v)) for v in metrics.values())
    env.close()


# ------------------------------------------------------------------------------------------------------- replay
def test_replay_stores_documented_keys_and_samples_per_robot_slices_across_episodes():
    algo = make_algo(TinyNavEnv(num_robots=3))
    env = TinyNavEnv(num_robots=3, episode_length=5, tag_streams=True)
    buffer, collection = algo.make_replay_buffer(), Collection(algo, env)
    for _ in range(3):  # three collector batches of 7 steps: slices of 8 must span batches
        buffer.extend(collection.batch(7))
    sample = buffer.sample().reshape(-1, algo.cfg.seq_len)
    stored = set(buffer.storage[:].keys(True, True))
    assert set(STORED_KEYS) <= stored and "state" not in stored and ("collector", "traj_ids") not in stored
    tick, robot = sample["next", "observation"][..., 0], sample["next", "observation"][..., 1]
    assert torch.allclose(tick.diff(dim=-1), torch.full_like(tick[:, 1:], 1e-3), atol=1e-6)  # contiguous in time
    assert (robot == robot[:, :1]).all()  # one robot per slice
    assert sample["is_init"][:, 1:].any()  # slices cross episode starts (5-step episodes, 8-step slices)


def _stream_batch(n: int, steps: int, rewards: dict[tuple[int, int], float], first: int = 0) -> TensorDict:
    """A collector-like ``[n, steps]`` batch whose observation is (step index from ``first``, robot), with the given
    rewards at (robot, step in this batch)."""
    tick = torch.arange(first, first + steps, dtype=torch.float32).expand(n, steps)
    robot = torch.arange(n, dtype=torch.float32)[:, None].expand(n, steps)
    reward = torch.zeros(n, steps, 1)
    for (r, t), value in rewards.items():
        reward[r, t] = value
    flag = torch.zeros(n, steps, 1, dtype=torch.bool)
    return TensorDict({"action": torch.zeros(n, steps, 2), "is_init": flag.clone(),
                       ("next", "observation"): torch.stack([tick, robot, torch.zeros_like(tick)], -1),
                       ("next", "reward"): reward, ("next", "done"): flag.clone(),
                       ("next", "terminated"): flag.clone(), ("next", "truncated"): flag.clone()}, [n, steps])


def test_reward_replay_fraction_draws_slices_around_positive_rewards():
    """algo.reward_replay_fraction: that share of the slices holds a stored positive reward, still one robot's
    contiguous stream; the other slices come from the uniform sampler; 0 changes nothing; bad values are named."""
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="algo.reward_replay_fraction"):
        debug_config(reward_replay_fraction=1.0)
    algo = make_algo(TinyNavEnv(num_robots=4), reward_replay_fraction=0.5, batch_size=8)
    buffer, t = algo.make_replay_buffer(), algo.cfg.seq_len
    buffer.extend(_stream_batch(4, 40, {}))
    plain = buffer.sample().reshape(-1, t)  # no positive reward stored yet: uniform slices only
    assert plain.shape[0] == 8 and not (plain["next", "reward"] > 0).any()
    buffer.extend(_stream_batch(4, 40, {(1, 10): 100.0, (3, 33): 100.0}, first=40))  # rows 50 and 73, robots 1, 3
    uniform = make_algo(TinyNavEnv(num_robots=4), batch_size=8).make_replay_buffer()
    uniform.extend(_stream_batch(4, 40, {}))
    uniform.extend(_stream_batch(4, 40, {(1, 10): 100.0, (3, 33): 100.0}, first=40))
    places, biased_hits, uniform_hits = set(), 0, 0
    for _ in range(20):
        sample = buffer.sample().reshape(-1, t)
        tick, robot = sample["next", "observation"][..., 0], sample["next", "observation"][..., 1]
        assert (tick.diff(dim=-1) == 1).all() and (robot == robot[:, :1]).all()  # contiguous, one robot each
        rewarded = (sample["next", "reward"][..., 0] > 0)
        assert rewarded[:4].any(dim=1).all()  # the first half of the slices hold a goal reward ...
        places |= set(rewarded[:4].float().argmax(dim=1).tolist())  # ... at varying places in the slice
        assert set(robot[:4, 0].tolist()) <= {1.0, 3.0}
        biased_hits += int(rewarded.any(dim=1).sum())
        uniform_hits += int((uniform.sample().reshape(-1, t)["next", "reward"] > 0).any(dim=1).sum())
    assert len(places) >= 3 and biased_hits >= 80 and uniform_hits < 40  # uniform: ~1 slice in 40 holds one


def test_replay_rejects_unbatched_data():
    buffer = make_algo().make_replay_buffer()
    with pytest.raises(ValueError, match="num_robots, time"):
        buffer.extend(TensorDict({}, [5]))


# ------------------------------------------------------------------------------------------------------- learning
def test_world_model_loss_falls_on_a_fixed_batch(fixed_batch):
    torch.manual_seed(0)
    algo = make_algo(model_lr=3e-3)
    history = []
    for _ in range(100):
        metrics = algo.update(fixed_batch.clone())
        # the KL terms sit on their free-bits floor: watch reconstruction, reward and continuation
        history.append(metrics["loss_model_reco"] + metrics["loss_model_reward"] + metrics["loss_model_continue"])
    first, last = sum(history[:3]) / 3, sum(history[-5:]) / 5
    assert last < 0.25 * first, (first, last)
    assert algo.num_updates == 100


def test_update_returns_every_loss_term_as_float(fixed_batch):
    metrics = make_algo().update(fixed_batch.clone())
    expected = {"loss_model_reco", "loss_model_reward", "loss_model_dynamic", "loss_model_representation",
                "loss_model_continue", "loss_actor", "loss_value", "loss_replay_value", "actor_entropy",
                "return_scale", "loss_total"}
    assert expected <= set(metrics)
    assert all(isinstance(v, float) for v in metrics.values())


@pytest.mark.parametrize("policy_dist", ["tanh_normal", "trunc_normal"])
def test_imagined_rollouts_have_the_horizon_and_spec_shapes(fixed_batch, policy_dist):
    algo = make_algo(policy_dist=policy_dist)
    sizes, horizon = algo.sizes, algo.cfg.imagination_horizon
    start = TensorDict(state=torch.zeros(6, sizes.stoch * sizes.classes), belief=torch.randn(6, sizes.deter),
                       batch_size=[6])
    losses, imagined = algo.actor_loss(start)
    assert imagined.batch_size == (6, horizon)
    assert imagined["state"].shape == (6, horizon, sizes.stoch * sizes.classes)
    assert imagined["next", "belief"].shape == (6, horizon, sizes.deter)
    assert imagined["action"].shape == (6, horizon, 2)
    assert imagined["next", "reward"].shape == (6, horizon, 1)
    assert imagined["lambda_target"].shape == (6, horizon, 1)
    assert imagined["discount_weight"].shape == (6, horizon, 1)
    action = imagined["action"]
    assert (action[..., 0] >= 0).all() and (action[..., 0] <= 1).all() and (action[..., 1].abs() <= 1).all()
    # one-hot categoricals in the imagined states
    one_hot = imagined["next", "state"].reshape(6, horizon, sizes.stoch, sizes.classes)
    assert torch.allclose(one_hot.sum(-1), torch.ones(6, horizon, sizes.stoch))
    assert losses["loss_actor"].shape == ()


def test_trunc_normal_stays_in_the_box_with_an_entropy_floor_and_acts_on_its_mode():
    low, high = torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0])
    loc = torch.tensor([[0.0, 0.0], [8.0, -8.0], [-3.0, 0.5]], requires_grad=True)
    dist = TanhLocTruncatedNormal(loc, torch.full((3, 2), 0.1), low, high)
    sample = dist.rsample((4000,))
    assert ((sample >= low) & (sample <= high)).all()
    # a mean on the bound still explores inside the box (a squashed sample would sit on the bound)
    assert sample[:, 1, 0].min() < 0.9 and sample[:, 1, 1].max() > -0.9
    expected_mode = low + (high - low) / 2 * (torch.tanh(loc.detach()) + 1)
    assert torch.allclose(dist.deterministic_sample, expected_mode.clamp(low, high), atol=1e-6)
    assert has_analytic_entropy(dist) and dist.entropy().requires_grad  # the entropy bonus has a gradient
    entropy = dist.entropy().detach()
    # at the smallest std the entropy is bounded below: at the centre by the normal's, on a bound by half of it
    centre = 2 * (0.5 * math.log(2 * math.pi * math.e * 0.1**2)) + math.log(0.5)
    assert abs(float(entropy[0]) - centre) < 1e-3 and float(entropy[1]) >= centre - 2 * math.log(2) - 1e-3
    assert torch.allclose(-dist.log_prob(sample).detach().mean(0), entropy, atol=0.05)
    # the closed forms are TorchRL's truncated normal's, on the same box-mapped location and scale
    reference = TruncatedNormal(dist.loc, dist.scale, low=low, high=high)
    inside = sample[:50].detach()
    assert torch.allclose(dist.log_prob(inside), reference.log_prob(inside), rtol=1e-4, atol=1e-4)
    assert torch.allclose(entropy, reference.entropy().detach(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("use_reinforce", [True, False])
def test_actor_loss_does_not_move_world_model_or_critic(fixed_batch, use_reinforce):
    algo = make_algo(use_reinforce=use_reinforce)
    # imagination shares the very same modules as the world model
    wrapper = algo.imagination_env.world_model
    assert wrapper[0][0].module is algo.parts.prior
    assert wrapper[1][0].module is algo.parts.reward_net
    assert algo.continuation[0].module is algo.parts.continuation_net
    assert algo.collect_policy.policy[1].module is algo.parts.encoder
    start = TensorDict(state=torch.zeros(8, algo.sizes.stoch * algo.sizes.classes),
                       belief=torch.randn(8, algo.sizes.deter), batch_size=[8])
    start["state"][:, :: algo.sizes.classes] = 1.0
    losses, _ = algo.actor_loss(start)
    algo.optimizer.zero_grad(set_to_none=True)
    losses["loss_actor"].backward()
    assert all(p.grad is None or not p.grad.any() for p in algo.parts.world_model.parameters())
    assert all(p.grad is None or not p.grad.any() for p in algo._critic_parameters())
    assert any(p.grad is not None and p.grad.any() for p in algo.actor.parameters())


def test_slow_critic_moves_only_through_the_soft_update(fixed_batch):
    algo = make_algo()
    target = algo.value_loss.target_value_model_params.clone()
    online = algo.value_loss.value_model_params.clone()
    algo.update(fixed_batch.clone())
    new_online = algo.value_loss.value_model_params
    new_target = algo.value_loss.target_value_model_params
    tau = algo.cfg.slow_critic_tau
    for key, value in new_target.items(True, True):
        # one SoftUpdate: target <- (1 - tau) target + tau online (the online value after the optimiser step)
        expected = (1 - tau) * target[key] + tau * new_online[key].detach()
        assert torch.allclose(value, expected, atol=1e-6), key
    assert not all(torch.equal(online[k], new_online[k]) for k in online.keys(True, True))


# ------------------------------------------------------------------------------------------------------- acting
def test_policy_keeps_per_robot_state_and_resets_exactly_where_an_episode_starts():
    torch.manual_seed(0)
    algo = make_algo(TinyNavEnv(num_robots=4))
    tenv = TransformedEnv(TinyNavEnv(num_robots=4, episode_length=100), Compose(*algo.env_transforms()))
    td = tenv.reset()
    assert td["is_init"].all() and not td["belief"].any()
    with torch.no_grad():
        for _ in range(3):
            td = step_mdp(tenv.step(algo.collect_policy(td)))
        carried = td.select("state", "belief", "previous_action").clone()
        assert carried["belief"].abs().sum(-1).gt(0).all() and not td["is_init"].any()
        # robot 1 alone starts a new episode (the collector's partial reset)
        td.set("_reset", torch.tensor([False, True, False, False]).unsqueeze(-1))
        td = tenv.reset(td)
        assert td["is_init"].squeeze(-1).tolist() == [False, True, False, False]
        for key in ("state", "belief", "previous_action"):
            assert not td[key][1].any(), key
            assert torch.equal(td[key][[0, 2, 3]], carried[key][[0, 2, 3]]), key
        acted = algo.eval_policy(td.clone())
        # the reset robot's belief is the one a fresh start gives; the others continue from their carried state
        fresh = td.clone()
        for key in ("state", "belief", "previous_action"):
            fresh[key] = torch.zeros_like(fresh[key])
        fresh["is_init"] = torch.ones_like(fresh["is_init"])
        from_zero = algo.eval_policy(fresh)
        assert torch.allclose(acted["belief"][1], from_zero["belief"][1])
        assert not torch.allclose(acted["belief"][[0, 2, 3]], from_zero["belief"][[0, 2, 3]])
        # the estimator itself zeroes the carried state where is_init, even if the primer did not
        dirty = td.clone()
        dirty["belief"][1] = 5.0
        assert torch.allclose(algo.eval_policy(dirty)["belief"], acted["belief"])
        # the carry puts this step's latent and action into ("next", ...) for the next step
        assert torch.equal(acted["next", "belief"], acted["belief"])
        assert torch.equal(acted["next", "previous_action"], acted["action"])


def test_policies_set_their_exploration_type_explicitly():
    """Collection samples and evaluation takes the mode, whatever the global exploration type (a compiled learner
    step can leave it at DETERMINISTIC)."""
    torch.manual_seed(0)
    algo = make_algo()
    td = TransformedEnv(TinyNavEnv(), Compose(*algo.env_transforms())).reset()

    def mode_given_latent(acted):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return algo.actor(acted.select("state", "belief").clone())["action"]

    with torch.no_grad():
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            collected = algo.collect_policy(td.clone())
        with set_exploration_type(ExplorationType.RANDOM):
            evaluated = algo.eval_policy(td.clone())
        assert not torch.allclose(collected["action"], mode_given_latent(collected))
        assert torch.allclose(evaluated["action"], mode_given_latent(evaluated))
        # the mode maps tanh(loc) onto the spec's box: linear velocity in [0, 1]
        low, high = torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0])
        expected = low + (high - low) * (evaluated["loc"].tanh() + 1) / 2
        assert torch.allclose(evaluated["action"], expected, atol=1e-5)


# ------------------------------------------------------------------------------------------------------- state
def test_state_dict_round_trip_continues_identically(fixed_batch):
    torch.manual_seed(0)
    first = make_algo()
    first.update(fixed_batch.clone())
    torch.manual_seed(123)
    second = make_algo()
    state = first.state_dict()
    second.load_state_dict(state)
    assert second.num_updates == first.num_updates == 1
    for (k1, v1), (k2, v2) in zip(first.loss.state_dict().items(), second.loss.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2), k1
    assert torch.equal(first.actor_loss.retnorm.low, second.actor_loss.retnorm.low)
    torch.manual_seed(7)
    m1 = first.update(fixed_batch.clone())
    torch.manual_seed(7)
    m2 = second.update(fixed_batch.clone())
    assert m1 == m2
    rms = [algo.optimizer.state_dict()["state"][0]["rms"] for algo in (first, second)]
    assert torch.equal(*rms)


def test_two_seeded_runs_are_identical():
    def run(seed: int) -> tuple[list[dict], DreamerV3]:
        torch.manual_seed(seed)
        algo = make_algo(TinyNavEnv(num_robots=3))
        buffer, collection = algo.make_replay_buffer(), Collection(algo, TinyNavEnv(num_robots=3, seed=seed))
        metrics = []
        for _ in range(2):
            buffer.extend(collection.batch(10))
            metrics += [algo.update(buffer.sample()) for _ in range(2)]
        return metrics, algo

    (m1, a1), (m2, a2), (m3, _) = run(0), run(0), run(1)
    assert m1 == m2 and m1 != m3
    for (k, v1), v2 in zip(a1.loss.state_dict().items(), a2.loss.state_dict().values()):
        assert torch.equal(v1, v2), k


def test_mismatched_or_foreign_state_dicts_are_clear_errors():
    small = make_algo(TinyNavEnv(beams=10))
    wide = make_algo(TinyNavEnv(beams=360))
    with pytest.raises(ValueError, match="obs_dim=14->364"):
        wide.load_state_dict(small.state_dict())
    with pytest.raises(ValueError, match="not a DreamerV3"):
        small.load_state_dict({"algorithm": "sac"})
    broken = small.state_dict()
    broken["loss"] = {k: v for i, (k, v) in enumerate(broken["loss"].items()) if i}
    with pytest.raises(ValueError, match="could not be loaded"):
        small.load_state_dict(broken)


# ------------------------------------------------------------------------------------------------------- config
def test_yaml_presets_compose_and_inherit():
    ConfigStore.instance().store(name="dreamerv3_schema", node=DreamerV3Config)
    with initialize_config_dir(config_dir=str(ALGO_CONF), version_base="1.3"):
        study = compose(config_name="dreamerv3")
        small = compose(config_name="dreamerv3_small")
        with pytest.raises(Exception, match="not_a_field"):
            compose(config_name="dreamerv3", overrides=["not_a_field=1"])
        with pytest.raises(Exception, match="deter"):  # the schema types every field
            compose(config_name="dreamerv3_small", overrides=["deter=wide"])
    study_cfg, small_cfg = coerce_config(study), coerce_config(small)
    # the YAML holds the schema's defaults but for DreamerV3's actor and the compiled losses (the schema keeps what
    # older runs load with: their configs lack both fields)
    assert study_cfg == DreamerV3Config(presets=study_cfg.presets, policy_dist="trunc_normal", compile_losses=True)
    assert small_cfg.policy_dist == "trunc_normal" and DreamerV3Config().policy_dist == "tanh_normal"
    assert small_cfg.compile_losses and not DreamerV3Config().compile_losses
    assert study_cfg.presets["debug"]["compile_losses"] is False  # CI trains the debug preset eagerly
    assert (study_cfg.deter, study_cfg.stoch, study_cfg.classes, study_cfg.encoder_units) == (256, 16, 16, 512)
    replay = (study_cfg.batch_size, study_cfg.seq_len, study_cfg.train_ratio, study_cfg.prefill_steps)
    assert replay == (16, 64, 512, 500)
    assert small_cfg.name == "dreamerv3_small" and small_cfg.builder == study_cfg.builder
    assert (small_cfg.deter, small_cfg.stoch, small_cfg.encoder_layers, small_cfg.head_units) == (128, 8, 3, 128)
    assert (small_cfg.train_ratio, small_cfg.seq_len, small_cfg.lr_warmup_steps) == (64, 32, 0)
    assert small_cfg.model_lr == 3e-4 and small_cfg.reco_part_weights == {"goal": 100.0}
    assert "debug" in small_cfg.presets


def test_bad_config_values_name_the_field():
    with pytest.raises(ValueError, match="algo.deter"):
        debug_config(deter=30, num_blocks=8)
    with pytest.raises(ValueError, match="algo.discount"):
        debug_config(discount=1.0)
    with pytest.raises(ValueError, match="algo.policy_dist: 'normal' is not allowed; it must be one of tanh_normal"):
        debug_config(policy_dist="normal")
    with pytest.raises(ValueError, match="unknown algo field"):
        coerce_config({"deterr": 3})
    with pytest.raises(ValueError, match="algo.cudagraph"):
        make_algo(cudagraph=True)
    with pytest.raises(ValueError, match="observation_key"):
        build_dreamerv3(debug_config(observation_key="pixels"), TinyNavEnv())


# ------------------------------------------------------------------------------------- part-weighted reconstruction
def test_reco_part_weights_add_exactly_the_weighted_part_error(fixed_batch):
    """loss_model_reco_<part> = weight x the per-step summed squared symlog error of that slice; {} adds nothing;
    the other terms are the parent's, unchanged."""
    from torchrl.objectives.dreamer_v3 import symlog

    slices = {"lidar": slice(0, 10), "goal": slice(10, 12), "prev_action": slice(12, 14)}
    torch.manual_seed(0)
    plain = DreamerV3(debug_config(), obs_dim=14, action_spec=TinyNavEnv(2).action_spec_unbatched, num_robots=4,
                      observation_slices=slices)
    torch.manual_seed(0)
    weighted = DreamerV3(debug_config(reco_part_weights={"goal": 7.0}), obs_dim=14,
                         action_spec=TinyNavEnv(2).action_spec_unbatched, num_robots=4, observation_slices=slices)
    sample = plain._prepare(fixed_batch)
    torch.manual_seed(1)
    base, _ = plain.model_loss(sample.clone())
    torch.manual_seed(1)
    losses, out = weighted.model_loss(weighted._prepare(fixed_batch))
    assert "loss_model_reco_goal" not in base.keys() and "loss_model_reco_goal" in losses.keys()
    for key in base.keys():
        torch.testing.assert_close(losses[key], base[key])
    target = symlog(out["next", "observation"])[..., 10:12]
    prediction = symlog(out["next", "reco_observation"])[..., 10:12]
    expected = 7.0 * (target - prediction).pow(2).sum(-1).mean()
    torch.testing.assert_close(losses["loss_model_reco_goal"], expected.unsqueeze(-1))
    # it is part of what the optimiser minimises
    assert "loss_model_reco_goal" in weighted.update(fixed_batch)


def test_reco_part_weights_name_unknown_parts_and_bad_weights():
    with pytest.raises(ValueError, match="reco_part_weights: 'goal' is not a part.*none"):
        DreamerV3(debug_config(reco_part_weights={"goal": 1.0}), obs_dim=14,
                  action_spec=TinyNavEnv(2).action_spec_unbatched)
    with pytest.raises(ValueError, match="'gaol' is not a part.*'lidar', 'goal'"):
        DreamerV3(debug_config(reco_part_weights={"gaol": 1.0}), obs_dim=14,
                  action_spec=TinyNavEnv(2).action_spec_unbatched,
                  observation_slices={"lidar": slice(0, 10), "goal": slice(10, 12)})
    for weight in (-1.0, float("nan"), float("inf")):
        message = "algo.reco_part_weights.goal: .* is not allowed; it must be a finite number >= 0"
        with pytest.raises(ValueError, match=message):
            debug_config(reco_part_weights={"goal": weight})


def test_the_nav_env_names_its_observation_parts():
    from tb3nav.envs.nav_env import NavEnvConfig, make_env

    env = make_env(NavEnvConfig(stage="1", num_robots=2, beams=10, backend="tensor"), seed=0)
    td = env.reset()
    for key, part in env.observation_slices.items():
        assert torch.equal(td["observation"][..., part], td[key])
    algo = build_dreamerv3(debug_config(reco_part_weights={"goal": 3.0}), env)
    assert algo.model_loss.part_weights == {"goal": (slice(10, 12), 3.0)}


# ------------------------------------------------------------------------------------------------ compiled losses
# A cold Inductor compile of the three debug-size losses costs about 330 s of CPU, a CI suite's worth of headroom
# (make test-all runs it; make bench-learner and the study presets compile the same code).
@pytest.mark.slow
def test_compiled_losses_update_as_the_eager_ones(fixed_batch):
    """Same math: with ``compile_losses`` three updates on the same batches and seeds give the eager path's
    metrics and weights within 1e-5 relative, and each gradient within 1e-5 of the eager one's norm (fused kernels
    sum in another order; Inductor's ``fallback_random`` draws the same samples)."""
    torch.manual_seed(0)
    eager = make_algo()
    compiled = make_algo(compile_losses=True)
    compiled.load_state_dict(eager.state_dict())
    for i in range(3):
        metrics = []
        for algo in (eager, compiled):
            torch.manual_seed(i)
            metrics.append(algo.update(fixed_batch.clone()))
        for key, value in metrics[0].items():
            assert metrics[1][key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
        for a, b in zip(compiled.loss.parameters(), eager.loss.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
            if b.grad is not None:
                assert (a.grad - b.grad).norm() <= 1e-5 * b.grad.norm() + 1e-7


def test_a_failing_compiler_falls_back_to_eager_with_one_warning():
    from tb3nav.modules.compiled import compiled_or_eager

    def broken_backend(graph, example_inputs):
        raise RuntimeError("no C++ compiler")

    fn = compiled_or_eager(lambda x: x * 2, "the test function", backend=broken_backend)
    with pytest.warns(RuntimeWarning, match="torch.compile of the test function failed") as record:
        assert torch.equal(fn(torch.ones(3)), torch.full((3,), 2.0))
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(fn(torch.ones(3)), torch.full((3,), 2.0))
