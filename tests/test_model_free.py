"""Properties of the SAC / DDPG / TD3 baselines (tb3nav.modules.model_free): shapes from specs, action bounds,
gradient isolation of the losses, targets moved only by the SoftUpdate updater, DDPG == TD3 with options,
checkpoint round trips, the study's parameter counts, and a tiny learning test on a one-step bandit."""

from __future__ import annotations

import copy
import io
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss, ValueEstimators

from tb3nav.modules.model_free import SAC, TD3, SACConfig, TD3Config, TransitionReplayBuffer, build_sac, build_td3
from tb3nav.modules.networks import q_critic
from tb3nav.platform.config import ALGO_SCHEMAS

CONF_ALGO = Path(__file__).resolve().parents[1] / "conf" / "algo"
LOW, HIGH = torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0])
SMALL = {"actor_hidden": [32, 32], "critic_hidden": [32, 32], "batch_size": 32, "replay_size": 1000}


class ToyBanditEnv(EnvBase):
    """Batched one-step task with the nav env's key layout: observation ``[N, beams + 4]`` (a constant), action
    ``[N, 2]`` in ``[0, 1] x [-1, 1]``, reward ``-|a - target|^2``, every step terminal."""

    def __init__(self, num_envs: int = 8, beams: int = 10, target=(0.25, -0.5)):
        super().__init__(batch_size=torch.Size([num_envs]))
        n, d = num_envs, beams + 4
        self.target = torch.tensor(target)
        self.observation_spec = Composite(observation=Unbounded((n, d)), shape=(n,))
        self.action_spec = Bounded(LOW.expand(n, 2), HIGH.expand(n, 2), (n, 2))
        self.reward_spec = Unbounded((n, 1))
        flag = Categorical(2, (n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,))

    def _set_seed(self, seed):
        pass  # deterministic

    def _flags(self, value: bool):
        return torch.full((*self.batch_size, 1), value, dtype=torch.bool)

    def _observation(self):
        return torch.full((*self.batch_size, self.observation_spec["observation"].shape[-1]), 0.5)

    def _reset(self, tensordict=None):
        f = self._flags(False)
        return TensorDict(
            observation=self._observation(), done=f, terminated=f, truncated=f, batch_size=self.batch_size
        )

    def _step(self, tensordict):
        reward = -((tensordict["action"] - self.target) ** 2).sum(-1, keepdim=True)
        return TensorDict(
            observation=self._observation(),
            reward=reward,
            done=self._flags(True),
            terminated=self._flags(True),
            truncated=self._flags(False),
            batch_size=self.batch_size,
        )


def yaml_config(name: str, **overrides):
    """conf/algo/<name>.yaml merged into its schema (what Hydra composes), with overrides."""
    raw = OmegaConf.load(CONF_ALGO / f"{name}.yaml")
    assert list(raw.defaults) == [f"{name}_schema", "_self_"]
    raw.pop("defaults")
    cfg = OmegaConf.merge(OmegaConf.structured(ALGO_SCHEMAS[name]), raw, overrides)
    return cfg


BUILDERS = {"sac": build_sac, "td3": build_td3, "ddpg": build_td3}


def build(name: str, env=None, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    env = env if env is not None else ToyBanditEnv()
    cfg = yaml_config(name, **{**SMALL, **overrides})
    return BUILDERS[name](cfg, env, "cpu")


def random_batch(batch_size: int = 32, observation_dim: int = 14, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    action = LOW + (HIGH - LOW) * torch.rand(batch_size, 2, generator=g)
    terminated = torch.rand(batch_size, 1, generator=g) < 0.2
    return TensorDict(
        {
            "observation": torch.randn(batch_size, observation_dim, generator=g),
            "action": action,
            "next": {
                "observation": torch.randn(batch_size, observation_dim, generator=g),
                "reward": torch.randn(batch_size, 1, generator=g),
                "done": terminated.clone(),
                "terminated": terminated,
            },
        },
        batch_size=[batch_size],
    )


def grads(params) -> list[torch.Tensor | None]:
    return [p.grad for p in params.values(True, True) if p.requires_grad]


def no_grad_flow(params) -> bool:
    return all(g is None or torch.count_nonzero(g) == 0 for g in grads(params))


def has_grad_flow(params) -> bool:
    return any(g is not None and torch.count_nonzero(g) > 0 for g in grads(params))


ALGOS = ["sac", "td3", "ddpg"]


# --------------------------------------------------------------------------------------------------- configs
def test_schemas_registered_and_ddpg_is_td3_options():
    assert ALGO_SCHEMAS["sac"] is SACConfig
    assert ALGO_SCHEMAS["td3"] is TD3Config and ALGO_SCHEMAS["ddpg"] is TD3Config
    td3, ddpg = build("td3"), build("ddpg")
    assert type(td3) is TD3 and type(ddpg) is TD3 and type(build("sac")) is SAC
    # DDPG = TD3 with these options, nothing else.
    assert ddpg.cfg.num_critics == 1 and ddpg.cfg.policy_noise == 0.0 and ddpg.cfg.actor_delay == 1
    assert ddpg.cfg.exploration.kind == "ou" and td3.cfg.exploration.kind == "gaussian"
    assert any(isinstance(t, InitTracker) for t in ddpg.env_transforms()) and td3.env_transforms() == []


def test_study_defaults_in_yaml():
    sac, td3, ddpg = (OmegaConf.to_object(yaml_config(n)) for n in ALGOS)
    assert (sac.actor_lr, sac.critic_lr, sac.tau, sac.reward_scale) == (3e-4, 3e-4, 0.001, 2.0)
    assert (ddpg.actor_lr, ddpg.critic_lr, ddpg.tau) == (1e-4, 1e-3, 0.001)
    assert (td3.actor_lr, td3.critic_lr, td3.tau, td3.actor_delay) == (1e-3, 1e-3, 0.005, 2)
    assert (td3.policy_noise, td3.noise_clip, td3.exploration.sigma) == (0.2, 0.5, 0.1)
    for cfg in (sac, td3, ddpg):
        assert cfg.actor_hidden == [400, 300] and cfg.critic_hidden == [400, 300]
        assert (cfg.gamma, cfg.batch_size, cfg.replay_size) == (0.99, 128, 100_000)
        assert set(cfg.presets["debug"]) >= {"actor_hidden", "critic_hidden", "batch_size", "replay_size"}


@pytest.mark.parametrize(
    "name, overrides, field",
    [
        ("td3", {"exploration": {"kind": "uniform"}}, "algo.exploration.kind"),
        ("sac", {"loss_function": "huber"}, "algo.loss_function"),
        ("td3", {"actor_delay": 0}, "algo.actor_delay"),
        ("sac", {"tau": 1.5}, "algo.tau"),
    ],
)
def test_bad_values_are_value_errors_naming_the_field(name, overrides, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        build(name, **overrides)


def test_unknown_field_is_rejected():
    with pytest.raises(Exception, match="bogus"):
        build_sac({"bogus": 1}, ToyBanditEnv(), "cpu")


# ------------------------------------------------------------------------------------------ shapes and bounds
@pytest.mark.parametrize("name", ALGOS)
@pytest.mark.parametrize("beams", [10, 360])
def test_shapes_from_specs_and_actions_within_bounds(name, beams):
    env = ToyBanditEnv(num_envs=4, beams=beams)
    if name == "ddpg":
        env = TransformedEnv(env, InitTracker())
    algo = build(name, env)  # the same config for both beam counts
    assert algo.observation_dim == beams + 4
    td = env.reset()
    # Large observations push the pre-tanh outputs and the noise far out: actions must still stay in bounds.
    td["observation"] = 100 * torch.randn(4, beams + 4)
    for policy, mode in ((algo.collect_policy, ExplorationType.RANDOM), (algo.eval_policy, ExplorationType.RANDOM)):
        for _ in range(5):
            with torch.no_grad(), set_exploration_type(mode):
                action = policy(td.clone())["action"]
            assert action.shape == (4, 2)
            assert ((action >= LOW) & (action <= HIGH)).all(), action
    rollout = env.rollout(3, algo.collect_policy, break_when_any_done=False)
    assert rollout["action"].shape == (4, 3, 2)


@pytest.mark.parametrize("name", ALGOS)
def test_eval_policy_is_deterministic(name):
    algo = build(name)
    td = ToyBanditEnv().reset()
    td["observation"] = torch.randn(8, 14)
    td["is_init"] = torch.ones(8, 1, dtype=torch.bool)  # what InitTracker writes at an episode start (OU reads it)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # even inside a RANDOM context
        a1, a2 = algo.eval_policy(td.clone())["action"], algo.eval_policy(td.clone())["action"]
        c1, c2 = algo.collect_policy(td.clone())["action"], algo.collect_policy(td.clone())["action"]
    assert torch.equal(a1, a2)
    assert not torch.equal(c1, c2)  # exploration noise (OU state is per tensordict, starting at the same 0)


# ---------------------------------------------------------------------------------------- study param counts
# (beams, trainable total, total with target copies); TD3 matches the study exactly, SAC/DDPG differences are
# explained in the module docstring (SAC v1 value net vs v2 target Qs; the study's DDPG uses LayerNorm and a
# separate action layer).
PARAM_COUNTS = {
    ("td3", 10): (381_704, 763_408),  # study: 763,408
    ("td3", 360): (801_704, 1_603_408),  # study: 1,603,408
    ("sac", 10): (382_307, 637_109),  # study (v1): 635,508
    ("sac", 360): (802_307, 1_337_109),  # study (v1): 1,335,508
    ("ddpg", 10): (254_303, 508_606),  # study: 514,406
    ("ddpg", 360): (534_303, 1_068_606),  # study: 1,074,406
}


@pytest.mark.parametrize("name, beams", list(PARAM_COUNTS))
def test_parameter_counts_full_size(name, beams):
    torch.manual_seed(0)
    algo = BUILDERS[name](yaml_config(name), ToyBanditEnv(num_envs=2, beams=beams), "cpu")
    counts = algo.num_parameters()
    assert (counts["total"], counts["total_with_targets"]) == PARAM_COUNTS[(name, beams)]
    d = beams + 4
    assert counts["actor"] == 400 * d + (121_904 if name == "sac" else 121_302)
    assert counts["critic"] == algo.cfg.num_critics * (400 * d + 121_801)


# ------------------------------------------------------------------------------------------ gradient isolation
def test_sac_losses_touch_only_their_parameters():
    algo = build("sac")
    loss = algo.loss
    for term, moves, still in (
        ("loss_actor", ["actor"], ["critic", "alpha"]),
        ("loss_qvalue", ["critic"], ["actor", "alpha"]),
        ("loss_alpha", ["alpha"], ["actor", "critic"]),
    ):
        loss.zero_grad(set_to_none=True)
        loss(random_batch())[term].backward()
        params = {
            "actor": loss.actor_network_params,
            "critic": loss.qvalue_network_params,
            "alpha": TensorDict({"log_alpha": loss.log_alpha}),
        }
        for part in moves:
            assert has_grad_flow(params[part]), (term, part)
        for part in still:
            assert no_grad_flow(params[part]), (term, part)


@pytest.mark.parametrize("name", ["td3", "ddpg"])
def test_td3_losses_touch_only_their_parameters(name):
    loss = build(name).loss
    loss.zero_grad(set_to_none=True)
    loss.actor_loss(random_batch())[0].backward()
    assert has_grad_flow(loss.actor_network_params) and no_grad_flow(loss.qvalue_network_params)
    loss.zero_grad(set_to_none=True)
    loss.value_loss(random_batch())[0].backward()
    assert has_grad_flow(loss.qvalue_network_params) and no_grad_flow(loss.actor_network_params)


# --------------------------------------------------------------------------------------------- target updates
def target_and_source(loss):
    pairs = []
    for name, delayed in (("actor_network", loss.delay_actor), ("qvalue_network", loss.delay_qvalue)):
        if delayed:
            src = getattr(loss, f"{name}_params")
            tgt = getattr(loss, f"target_{name}_params")
            pairs += [(tgt.get(k), p) for k, p in src.items(True, True) if p.requires_grad]
    return pairs


@pytest.mark.parametrize("name", ALGOS)
def test_targets_move_only_through_the_updater_by_tau(name):
    algo = build(name)
    pairs = target_and_source(algo.loss)
    assert pairs and all(torch.equal(t, s) for t, s in pairs)  # targets start as copies
    before = [t.clone() for t, _ in pairs]
    # Gradient steps on every optimiser (no updater call) leave the targets alone ...
    batch = random_batch()
    losses = algo.loss(batch)
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    for opt in algo.optimizers.values():
        opt.zero_grad()
    total.backward()
    for opt in algo.optimizers.values():
        opt.step()
    assert all(torch.equal(t, b) for (t, _), b in zip(pairs, before))
    assert not all(torch.equal(s, b) for (_, s), b in zip(pairs, before))  # ... while the sources moved
    # ... and updater.step() moves them by exactly tau towards the sources.
    algo.target_updater.step()
    tau = algo.cfg.tau
    for (t, s), b in zip(pairs, before):
        torch.testing.assert_close(t, b + tau * (s.detach() - b), rtol=0, atol=1e-7)


def test_td3_targets_and_actor_move_every_actor_delay_updates():
    algo = build("td3")  # actor_delay 2
    pairs = target_and_source(algo.loss)
    actor = [p.detach().clone() for p in algo.loss.actor_network_params.values(True, True) if p.requires_grad]
    first = algo.update(random_batch(seed=1))  # update 0: critic + actor + targets
    assert first["actor_updated"] == 1.0
    snapshot = [t.clone() for t, _ in pairs]
    actor_after = [p.detach().clone() for p in algo.loss.actor_network_params.values(True, True) if p.requires_grad]
    assert not all(torch.equal(a, b) for a, b in zip(actor, actor_after))
    second = algo.update(random_batch(seed=2))  # update 1: critic only
    assert second["actor_updated"] == 0.0
    assert all(torch.equal(t, s) for (t, _), s in zip(pairs, snapshot))
    now = [p.detach() for p in algo.loss.actor_network_params.values(True, True) if p.requires_grad]
    assert all(torch.equal(a, b) for a, b in zip(actor_after, now))


# ------------------------------------------------------------------------------------ DDPG options == DDPGLoss
@pytest.mark.filterwarnings("ignore:No target network updater")  # the reference loss is never updated
def test_ddpg_options_compute_ddpg_losses():
    """TD3Loss with one critic, no smoothing noise (our DDPG) gives DDPGLoss's values on the same parameters."""
    algo = build("ddpg")
    critic = q_critic(14, 2, SMALL["critic_hidden"])
    algo.loss.qvalue_network_params[0].to_module(critic)  # copy the single critic's (== target's) values
    reference = DDPGLoss(algo.actor, critic, loss_function="l2", delay_actor=True, delay_value=True)
    reference.make_value_estimator(ValueEstimators.TD0, gamma=algo.cfg.gamma)
    batch = random_batch()
    ours_q, _ = algo.loss.value_loss(batch.clone())
    ours_actor, _ = algo.loss.actor_loss(batch.clone())
    ref_q, _ = reference.loss_value(batch.clone())
    ref_actor, _ = reference.loss_actor(batch.clone())
    torch.testing.assert_close(ours_q, ref_q)
    torch.testing.assert_close(ours_actor, ref_actor)


def test_sac_update_scales_rewards_of_its_copy_only():
    algo = build("sac")  # reward_scale 2 from sac.yaml
    batch = random_batch()
    rewards = batch["next", "reward"].clone()
    scaled = batch.clone()
    scaled["next", "reward"] = rewards * algo.cfg.reward_scale
    torch.manual_seed(3)
    expected = algo.loss(scaled)["loss_qvalue"].item()  # before any parameter moves
    torch.manual_seed(3)
    metrics = algo.update(batch)
    assert metrics["loss_qvalue"] == pytest.approx(expected, rel=1e-6)
    assert torch.equal(batch["next", "reward"], rewards)  # the caller's (replay buffer's) rewards are untouched


# ---------------------------------------------------------------------------------------------- replay buffer
def test_replay_buffer_flattens_n_by_t_batches():
    algo = build("sac")
    rb = algo.make_replay_buffer()
    assert isinstance(rb, TransitionReplayBuffer)
    env = ToyBanditEnv(num_envs=4)
    rollout = env.rollout(5, algo.collect_policy, break_when_any_done=False)  # [4, 5]
    rb.extend(rollout)
    assert len(rb) == 20
    sample = rb.sample()
    assert sample.batch_size == (SMALL["batch_size"],)
    assert sample["observation"].shape == (SMALL["batch_size"], 14)
    assert "loc" not in sample.keys()  # only the transition keys are stored


# ---------------------------------------------------------------------------------------- checkpoint round trip
def roundtrip(state):
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


@pytest.mark.parametrize("name", ALGOS)
def test_state_dict_round_trip_gives_identical_actions_and_losses(name):
    source = build(name, seed=0)
    for i in range(3):
        source.update(random_batch(seed=i))
    source.on_collected(random_batch(), 1000)
    state = roundtrip(source.state_dict())
    restored = build(name, seed=123)  # different initial weights
    restored.load_state_dict(state)
    assert restored.num_updates == source.num_updates == 3
    td = ToyBanditEnv().reset()
    td["observation"] = torch.randn(8, 14)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(source.eval_policy(td.clone())["action"], restored.eval_policy(td.clone())["action"])
    # The next update (same RNG) gives the same metrics: networks, targets and optimiser moments all restored.
    torch.manual_seed(7)
    m_source = source.update(random_batch(seed=9))
    torch.manual_seed(7)
    m_restored = restored.update(random_batch(seed=9))
    assert m_source == m_restored


def test_load_state_dict_mismatch_is_a_clear_value_error():
    sac_10 = build("sac")
    with pytest.raises(ValueError, match="observation_dim"):
        build("sac", ToyBanditEnv(beams=360)).load_state_dict(sac_10.state_dict())
    with pytest.raises(ValueError, match="algorithm"):
        build("td3").load_state_dict(sac_10.state_dict())
    with pytest.raises(ValueError, match="name"):
        build("ddpg").load_state_dict(build("td3").state_dict())
    bigger = build("sac", actor_hidden=[64, 32])
    with pytest.raises(ValueError, match="shapes"):
        bigger.load_state_dict(sac_10.state_dict())
    broken = copy.copy(sac_10.state_dict())
    broken.pop("optimizers")
    with pytest.raises(ValueError, match="missing"):
        build("sac").load_state_dict(broken)


# ------------------------------------------------------------------------------------------------ exploration
def test_exploration_annealing_follows_env_steps():
    algo = build("td3", exploration={"kind": "gaussian", "sigma": 0.1, "annealing_steps": 1000, "final_scale": 0.2})
    algo.on_collected(random_batch(), 500)
    assert algo.exploration.sigma.item() == pytest.approx(0.6)
    algo.on_collected(random_batch(), 5000)
    assert algo.exploration.sigma.item() == pytest.approx(0.2)
    ou = build("ddpg", exploration={"kind": "ou", "sigma": 0.2, "annealing_steps": 100, "final_scale": 0.0})
    ou.on_collected(random_batch(), 50)
    assert ou.exploration.eps.item() == pytest.approx(0.5)


# --------------------------------------------------------------------------------------------- tiny learning
@pytest.mark.parametrize("name", ALGOS)
def test_learns_one_step_bandit(name):
    """400 updates on the bandit bring the deterministic action near the target: squared error < 0.03 from 0.31
    (the untrained actor's centre action (0.5, 0)) — 10x closer. Measured: 0.003 (SAC), 0.015 (TD3), 0.001
    (DDPG) at seed 0; 0.018 at worst over seeds 0-2."""
    torch.set_num_threads(1)
    overrides = {"actor_hidden": [64, 64], "critic_hidden": [64, 64], "batch_size": 64, "replay_size": 5000}
    overrides |= {"actor_lr": 1e-3, "critic_lr": 1e-3, "prefill_steps": 0}
    if name == "sac":
        overrides["alpha_lr"] = 3e-3
    if name == "ddpg":  # OU noise with dt 0.01 barely explores in one-step episodes: Gaussian, same class
        overrides["exploration"] = {"kind": "gaussian", "sigma": 0.2}
    env = ToyBanditEnv()
    algo = build(name, env, seed=0, **overrides)
    rb = algo.make_replay_buffer()

    def error() -> float:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = algo.eval_policy(env.reset())["action"]
        return ((action - env.target) ** 2).sum(-1).mean().item()

    initial = error()
    td = env.reset()
    while algo.num_updates < 400:
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            td = env.step(algo.collect_policy(td))
        rb.extend(td.unsqueeze(-1))  # [N, 1]: the loop's [N, T] layout
        td = env.reset()
        if len(rb) >= 64:
            metrics = algo.update(rb.sample())
    assert all(torch.isfinite(torch.as_tensor(v)) for v in metrics.values()), metrics
    assert initial > 0.25
    assert error() < 0.03, (initial, error())


def assert_same_updates(fast, reference, updates: int) -> None:
    """``updates`` updates of both on the same batches and seeds give the same metrics, weights and gradients
    within 1e-5 relative."""
    for i in range(updates):
        torch.manual_seed(i)
        m_fast = fast.update(random_batch(seed=i))
        torch.manual_seed(i)
        m_ref = reference.update(random_batch(seed=i))
        assert m_fast.keys() == m_ref.keys()
        for key, value in m_ref.items():
            assert float(m_fast[key]) == pytest.approx(float(value), rel=1e-5, abs=1e-6, nan_ok=True), key
        for a, b in zip(fast.loss.parameters(), reference.loss.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
            if b.grad is not None:
                torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ALGOS)
def test_fused_adam_updates_equal_the_plain_adam_loop(name):
    """Same math: the updates (fused Adam, metrics as detached tensors) give the losses, gradients and weights of
    PyTorch's per-tensor Adam loop on the same batches and seed, within 1e-5 relative."""
    fast, plain = build(name, seed=0), build(name, seed=0)
    for key, opt in plain.optimizers.items():
        group = opt.param_groups[0]
        plain.optimizers[key] = torch.optim.Adam(group["params"], lr=group["lr"], foreach=False, fused=False)
    assert all(opt.defaults["fused"] for opt in fast.optimizers.values())
    assert_same_updates(fast, plain, updates=6)
