"""DreamerV3 with an MLP (VAE-style) LIDAR encoder, as a :class:`tb3nav.platform.algorithm.Algorithm`.

Hafner et al. 2023, "Mastering Diverse Domains through World Models" (https://arxiv.org/abs/2301.04104), composed
from TorchRL 0.15's parts: the networks of :mod:`tb3nav.modules.world_model` (``RSSMPriorV3`` block GRU,
``RSSMPosteriorV3``, ``RSSMRolloutV3``, ``DreamerV3MLP``, ``SymExpTwoHot``), ``DreamerV3ModelLoss`` /
``DreamerV3ActorLoss`` / ``DreamerV3ValueLoss`` / ``DreamerV3Loss``, one ``DreamerV3Optimizer`` (three parameter
groups: model, actor, critic) and ``DreamerV3OptimizationStepper``. Execution is a config choice:
``compile_losses`` (on in both presets, ``conf/algo/dreamerv3.yaml``), ``compile_train_step`` and ``cudagraph``.

Discount. The study's discount 0.997 is encoded as TorchRL's recipe does: the continuation head is trained
towards ``discount * (1 - terminated)`` (``continue_target_scale``), the imagination λ-returns use ``gamma=1``
with those continuations, and the replay value targets use ``continuation_horizon = 1 / (1 - discount)``.

Replay. A ``TensorDictReplayBuffer`` over ``LazyTensorStorage(ndim=2)`` holds one column per robot (time along
dim 0; the loop's ``[N, T]`` batches are written with ``dim_extend=1``). TorchRL's ``SliceSampler`` draws
``seq_len``-long slices inside one robot's stream (``end_key`` = :data:`STREAM_END_KEY`, which is never set), so a
slice may cross an episode boundary: the RSSM resets there on the stored ``is_init`` (as DreamerV3's replay does,
and short episodes such as an early goal or crash are not dropped). Stored keys (:data:`STORED_KEYS`):
``action``, ``is_init``, ``("next", observation | reward | done | terminated | truncated)``; the posterior
state/belief are not stored: each slice starts from the zero state (``is_init`` forced at its first step).

Parameter counts (``num_parameters``; trainable only: the slow critic is a non-trainable copy and is excluded), study
preset, against the study's 4,163,089 / 4,521,839 for 10 / 360 beams:

    part       10 beams    360 beams
    encoder   1,060,864    1,240,064   5 x (Linear + RMSNorm) of 512, input beams + 4
    rssm        824,576      824,576   block GRU (8 blocks) 363,776 + prior MLP 197,888 + posterior 262,912
    decoder   1,323,022    1,502,572   5 x 512 hidden + Linear(512, beams + 4)
    heads       461,056      461,056   reward 2 x 256 + 255 bins (263,167), continuation 2 x 256 + 1 (197,889)
    actor       198,660      198,660   2 x 256 + loc and scale heads
    critic      263,167      263,167   2 x 256 + 255 bins
    total     4,131,345    4,490,095   -31,744 (-0.76 % / -0.70 %)

The beam-dependent part matches the study exactly: 4,521,839 - 4,163,089 = 358,750 = 350 x 512 (encoder input
weights) + 350 x 513 (decoder output weights and biases). The 31,744 parameters we lack (0.7 %) are in the
beam-independent networks (latent model, heads, actor, critic), whose breakdown the study does not give.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase, InitTracker, TensorDictPrimer, Transform
from torchrl.envs.utils import ExplorationType
from torchrl.modules import RSSMStateEstimatorV3
from torchrl.objectives import (
    DreamerV3ActorLoss,
    DreamerV3Loss,
    DreamerV3ModelLoss,
    DreamerV3ValueLoss,
    SoftUpdate,
    ValueEstimators,
)
from torchrl.objectives.dreamer_v3 import categorical_kl_terms, symlog
from torchrl.trainers.algorithms import DreamerV3OptimizationStepper, DreamerV3Optimizer

from tb3nav.modules.compiled import compiled_or_eager
from tb3nav.modules.policies import FixedExplorationPolicy
from tb3nav.modules.replay import RewardCentredSliceSampler
from tb3nav.modules.world_model import (
    POLICY_DISTRIBUTIONS,
    WorldModelSizes,
    build_actor,
    build_continuation_model,
    build_critic,
    build_imagination_env,
    build_world_model,
)
from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.config import AlgoConfig, as_schema, require, require_int

__all__ = ["DreamerV3Config", "DreamerV3", "build_dreamerv3", "STORED_KEYS", "STREAM_END_KEY", "SequenceReplayBuffer"]

#: Marks the end of a robot's stream for the SliceSampler; written as all-False by :class:`SequenceReplayBuffer`, so
#: the only boundaries are the storage's write cursor (slices then cross episode ends, the RSSM resets on is_init).
STREAM_END_KEY = ("collector", "stream_end")


@dataclass
class DreamerV3Config(AlgoConfig, WorldModelSizes):
    """DreamerV3 hyperparameters; the defaults are the study's preset (``conf/algo/dreamerv3.yaml``).

    World model (see :class:`tb3nav.modules.world_model.WorldModelSizes`): ``deter``, ``hidden``, ``stoch`` x
    ``classes``, ``num_blocks``, ``dynamics_layers``, ``prior_layers``, ``posterior_layers``, ``encoder_layers`` x
    ``encoder_units``, ``decoder_layers`` x ``decoder_units``, ``head_layers`` x ``head_units`` (reward and
    continuation), ``num_bins``, ``unimix``, ``norm_eps``.
    Behaviour: ``actor_layers`` x ``actor_units``, ``critic_layers`` x ``critic_units``, ``policy_min_std`` /
    ``policy_max_std``, ``policy_dist`` (``trunc_normal``, DreamerV3's: a normal around ``tanh(loc)`` truncated to
    the action box; ``tanh_normal``: the squashed sample, whose entropy has no floor; see
    :data:`tb3nav.modules.world_model.POLICY_DISTRIBUTIONS`), ``imagination_horizon``, ``discount`` (see the module docstring), ``lmbda``,
    ``entropy_bonus``, ``use_reinforce`` (REINFORCE gradients, DreamerV3's choice, or dynamics/reparameterised
    gradients through the model), ``return_norm_*`` (EMA of the 5-95 % return percentiles), ``slow_critic_*``.
    Losses: ``free_bits`` (nats), ``lambda_dynamic`` / ``lambda_representation`` (KL balancing), ``lambda_reco``,
    ``lambda_reward``, ``lambda_continue``, ``replay_value_loss_weight``; ``reco_part_weights`` (``{}``: plain
    DreamerV3) adds ``weight x`` the summed squared symlog error of named parts of the observation (the env's
    ``observation_slices``, e.g. ``{goal: 100}``) as ``loss_model_reco_<part>`` (see
    :class:`PartWeightedModelLoss`).
    Optimiser (``DreamerV3Optimizer``: LaProp + AGC): ``model_lr``, ``actor_lr``, ``critic_lr``, ``agc``,
    ``optimizer_eps``, ``lr_warmup_steps``.
    Replay: ``batch_size`` x ``seq_len`` per update, ``train_ratio`` (replayed steps per env step),
    ``replay_capacity`` (transitions), ``prefill_steps`` (random env steps before learning; raised to
    ``num_robots * seq_len`` so that every robot's stream holds one slice), ``reward_replay_fraction`` (0, plain
    DreamerV3: the share of each batch's slices drawn around stored transitions with a positive reward, i.e. the
    sparse +100 goal events; see :class:`SequenceReplayBuffer`).
    Execution: ``compile_losses`` (``torch.compile`` of the world-model, actor and value losses' forwards, their
    backwards with them, through :func:`tb3nav.modules.compiled.compiled_or_eager`: cached on disk, eager with one
    warning where no compiler works), ``compile_train_step`` (TorchRL's compile of the whole step), ``cudagraph``
    (CUDA only), ``rssm_scan_unroll``, ``mixed_precision``.
    ``observation_key``: the env's flat observation entry.
    """

    name: str = "dreamerv3"
    builder: str = "tb3nav.modules.dreamer:build_dreamerv3"
    observation_key: str = "observation"
    # world model sizes: inherited from WorldModelSizes
    # actor-critic
    actor_layers: int = 2
    actor_units: int = 256
    critic_layers: int = 2
    critic_units: int = 256
    policy_min_std: float = 0.1
    policy_max_std: float = 1.0
    policy_dist: str = "tanh_normal"
    imagination_horizon: int = 15
    discount: float = 0.997
    lmbda: float = 0.95
    entropy_bonus: float = 3e-4
    use_reinforce: bool = True
    return_norm_rate: float = 0.01
    return_norm_low_quantile: float = 0.05
    return_norm_high_quantile: float = 0.95
    return_norm_min_scale: float = 1.0
    slow_critic_regularization: float = 1.0
    slow_critic_tau: float = 0.02
    # world-model loss
    free_bits: float = 1.0
    lambda_dynamic: float = 1.0
    lambda_representation: float = 0.1
    lambda_reco: float = 1.0
    reco_part_weights: dict[str, float] = field(default_factory=dict)
    lambda_reward: float = 1.0
    lambda_continue: float = 1.0
    replay_value_loss_weight: float = 0.3
    # optimiser
    model_lr: float = 1e-4
    actor_lr: float = 3e-5
    critic_lr: float = 3e-5
    agc: float = 0.3
    optimizer_eps: float = 1e-20
    lr_warmup_steps: int = 1000
    # replay
    batch_size: int = 16
    seq_len: int = 64
    train_ratio: float = 512.0
    replay_capacity: int = 500_000
    prefill_steps: int = 500
    reward_replay_fraction: float = 0.0
    # execution
    compile_losses: bool = False
    compile_train_step: bool = False
    cudagraph: bool = False
    rssm_scan_unroll: int = 8
    mixed_precision: bool = False
    presets: dict[str, Any] = field(default_factory=dict)

    def sizes(self) -> WorldModelSizes:
        """The world-model sizes of this config."""
        names = {f.name for f in dataclasses.fields(WorldModelSizes)}
        return WorldModelSizes(**{name: getattr(self, name) for name in names})

    def validate(self) -> "DreamerV3Config":
        """Raise :class:`tb3nav.platform.config.ConfigError` naming the first invalid field."""
        positive = ["deter", "hidden", "stoch", "classes", "num_blocks", "encoder_layers", "encoder_units",
                    "decoder_layers", "decoder_units", "head_layers", "head_units", "actor_layers", "actor_units",
                    "critic_layers", "critic_units", "imagination_horizon", "batch_size", "seq_len",
                    "replay_capacity", "num_bins", "rssm_scan_unroll"]
        for name in positive:
            require_int(f"algo.{name}", getattr(self, name), 1)
        require(self.deter % self.num_blocks == 0, "algo.deter", self.deter,
                f"it must be divisible by algo.num_blocks ({self.num_blocks})")
        require(0.0 < self.discount < 1.0, "algo.discount", self.discount, "it must be in (0, 1)")
        require(self.policy_dist in POLICY_DISTRIBUTIONS, "algo.policy_dist", self.policy_dist,
                f"it must be one of {', '.join(POLICY_DISTRIBUTIONS)}")
        require(0.0 <= self.lmbda <= 1.0, "algo.lmbda", self.lmbda, "it must be in [0, 1]")
        require(0.0 <= self.unimix < 1.0, "algo.unimix", self.unimix, "it must be in [0, 1)")
        require(0.0 < self.slow_critic_tau <= 1.0, "algo.slow_critic_tau", self.slow_critic_tau, "it must be in (0, 1]")
        require(self.train_ratio > 0, "algo.train_ratio", self.train_ratio, "it must be > 0")
        require_int("algo.prefill_steps", self.prefill_steps, 0)
        require(0.0 <= self.reward_replay_fraction < 1.0, "algo.reward_replay_fraction", self.reward_replay_fraction,
                "it must be in [0, 1)")
        for name in ("model_lr", "actor_lr", "critic_lr"):
            require(getattr(self, name) > 0, f"algo.{name}", getattr(self, name), "it must be > 0")
        for part, weight in dict(self.reco_part_weights).items():
            finite = isinstance(weight, (int, float)) and not isinstance(weight, bool) and 0.0 <= weight < math.inf
            require(finite, f"algo.reco_part_weights.{part}", weight, "it must be a finite number >= 0")
        return self


def coerce_config(cfg: DreamerV3Config | Mapping | DictConfig) -> DreamerV3Config:
    """A validated :class:`DreamerV3Config` from a dataclass, a dict or a Hydra ``DictConfig``."""
    return as_schema(cfg, DreamerV3Config, "algo")


def stored_keys(observation_key: NestedKey = "observation") -> list[NestedKey]:
    """The replay entries (everything the learner reads, nothing else)."""
    obs = ("next", *observation_key) if isinstance(observation_key, tuple) else ("next", observation_key)
    return ["action", "is_init", obs, ("next", "reward"), ("next", "done"), ("next", "terminated"),
            ("next", "truncated")]


STORED_KEYS = stored_keys()


class SequenceReplayBuffer(TensorDictReplayBuffer):
    """A ``TensorDictReplayBuffer`` that keeps only ``keys`` of each extended batch and marks no stream end.

    ``extend`` takes the loop's ``[N, T]`` collector batches (robots x time); the storage must be
    ``LazyTensorStorage(..., ndim=2)`` with ``dim_extend=1``, so each robot is one column. Slices come from the
    sampler (:meth:`DreamerV3.make_replay_buffer`: a :class:`~tb3nav.modules.replay.RewardCentredSliceSampler`).
    """

    def __init__(self, *, keys: list[NestedKey], **kwargs):
        super().__init__(**kwargs)
        self._stored_keys = list(keys)

    def extend(self, data: TensorDictBase, *args, **kwargs):
        if data.ndim != 2:
            raise ValueError(f"expected a [num_robots, time] batch, got batch_size {tuple(data.batch_size)}")
        missing = [k for k in self._stored_keys if k not in data.keys(True)]
        if missing:
            raise ValueError(f"the collected batch lacks the replay keys {missing}")
        data = data.select(*self._stored_keys)
        data.set(STREAM_END_KEY, torch.zeros(*data.batch_size, 1, dtype=torch.bool, device=data.device))
        return super().extend(data, *args, **kwargs)


def _carry(state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor):
    return state, belief, action


class PartWeightedModelLoss(DreamerV3ModelLoss):
    """TorchRL's :class:`DreamerV3ModelLoss` plus extra reconstruction weight on named parts of the observation.

    DreamerV3 sums the squared symlog error over every observed value, so a part's share of the decoder loss is its
    width times its variance. In the navigation task the 360-beam scan (scaled to [0, 1]) outweighs the two goal
    values, and once the KL is under its free bits the latent has no reason to keep the goal (``tb3nav-probe``
    measures this: the R^2 of each part's reconstruction). ``part_weights`` maps a name to ``(slice of the
    observation, weight)``; each adds ``loss_model_reco_<name>`` = weight x the per-step sum of that
    part's squared symlog error, averaged over batch and time like ``loss_model_reco``. Everything else is the parent.
    """

    def __init__(self, *args, part_weights: Mapping[str, tuple[slice, float]] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.part_weights = {name: (part, float(weight)) for name, (part, weight) in (part_weights or {}).items()}

    def forward(self, tensordict: TensorDictBase):
        losses, tensordict = super().forward(tensordict)
        if self.part_weights:
            target = symlog(tensordict.get(("next", self.tensor_keys.pixels)))
            prediction = symlog(tensordict.get(("next", self.tensor_keys.reco_pixels)))
            for name, (part, weight) in self.part_weights.items():
                error = (target[..., part] - prediction[..., part]).pow(2).sum(-1).mean()
                losses.set(f"loss_model_reco_{name}", (weight * error).unsqueeze(-1))
        return losses, tensordict


class DreamerV3(Algorithm):
    """DreamerV3 on a batched env with a flat observation and a bounded continuous action.

    Args:
        cfg: the algorithm config.
        obs_dim: width of ``cfg.observation_key``.
        action_spec: the env's *unbatched* ``Bounded`` action spec.
        num_robots: batch size of the env (for the prefill floor).
        device: where networks and updates live (replay stays on the CPU).
        observation_slices: named parts of the observation (``TurtleBot3NavEnv.observation_slices``), needed only
            by ``cfg.reco_part_weights``.

    Acting keys (policies read ``observation``, ``is_init``, ``state``, ``belief``, ``previous_action``; write
    ``symlog_observation``, ``encoded_latents``, ``state``, ``belief`` (the posterior of the current observation),
    ``loc``, ``scale``, ``action``, ``action_log_prob`` and carry ``("next", state | belief | previous_action)``).
    """

    optimizer_state_keys = ("stepper",)  # the optimiser and the slow critic's update progress
    run_state_keys = ("num_updates",)

    def __init__(self, cfg: DreamerV3Config, *, obs_dim: int, action_spec: Bounded, num_robots: int = 1,
                 device: torch.device | str = "cpu", observation_slices: Mapping[str, slice] | None = None):
        cfg = coerce_config(cfg)
        if not isinstance(action_spec, Bounded) or action_spec.ndim != 1:
            raise ValueError(f"DreamerV3 needs an unbatched 1-D Bounded action spec, got {action_spec}")
        self.cfg, self.device = cfg, torch.device(device)
        if cfg.cudagraph and self.device.type != "cuda":
            raise ValueError(f"algo.cudagraph=true needs a CUDA device, got device={self.device}")
        self.obs_dim, self.action_dim, self.num_robots = int(obs_dim), int(action_spec.shape[-1]), int(num_robots)
        self.sizes = cfg.sizes()
        self.updates_per_env_step = cfg.train_ratio / (cfg.batch_size * cfg.seq_len)
        self.prefill_steps = max(int(cfg.prefill_steps), self.num_robots * cfg.seq_len)
        self.num_updates = 0

        self._build_networks(action_spec)
        self.loss = self._build_losses(self._part_weights(observation_slices))
        if cfg.compile_losses:
            self._compile_loss_forwards()
        self.target_updater = SoftUpdate(self.value_loss, tau=cfg.slow_critic_tau)
        self.optimizer = self._build_optimizer()
        # Eager by default; compile_train_step / cudagraph are TorchRL's own options of the stepper.
        self.stepper = DreamerV3OptimizationStepper(
            self.loss, self.optimizer, self.target_updater, compile_train_step=cfg.compile_train_step,
            cudagraph=cfg.cudagraph, rssm_scan_unroll=cfg.rssm_scan_unroll if cfg.compile_train_step else None,
            mixed_precision=cfg.mixed_precision)
        self._needs_warmup = bool(cfg.compile_train_step or cfg.cudagraph)
        policy = self._acting_policy()
        self._collect_policy = FixedExplorationPolicy(policy, ExplorationType.RANDOM)
        self._eval_policy = FixedExplorationPolicy(policy, ExplorationType.DETERMINISTIC)

    # ------------------------------------------------------------------------------------------------ builders
    def _build_networks(self, action_spec: Bounded) -> None:
        """World model parts, the imagination env over them, the actor and the critic, on ``self.device``."""
        cfg, sizes = self.cfg, self.sizes
        with torch.device(self.device):
            self.parts = build_world_model(self.obs_dim, self.action_dim, sizes, observation_key=cfg.observation_key)
            action_spec = action_spec.clone().to(self.device)
            self.imagination_env = build_imagination_env(self.parts, sizes, action_spec, device=self.device)
            self.continuation = build_continuation_model(self.parts)
            self.actor = build_actor(sizes, action_spec, depth=cfg.actor_layers, num_cells=cfg.actor_units,
                                     min_std=cfg.policy_min_std, max_std=cfg.policy_max_std,
                                     dist=cfg.policy_dist)
            self.critic = build_critic(sizes, depth=cfg.critic_layers, num_cells=cfg.critic_units)

    def _part_weights(self, observation_slices: Mapping[str, slice] | None) -> dict[str, tuple[slice, float]]:
        """``cfg.reco_part_weights`` as (slice of the observation, weight), named parts checked against the env's."""
        part_weights = {}
        for part, weight in dict(self.cfg.reco_part_weights).items():
            if not observation_slices or part not in observation_slices:
                known = ", ".join(map(repr, observation_slices or {})) or "none (the env has no observation_slices)"
                raise ValueError(f"algo.reco_part_weights: {part!r} is not a part of the observation; known: {known}")
            part_weights[part] = (observation_slices[part], weight)
        return part_weights

    def _build_losses(self, part_weights: Mapping[str, tuple[slice, float]]) -> DreamerV3Loss:
        """TorchRL's world-model, actor and value losses, combined with the replay value loss (Hafner et al. 2023,
        sec. 3 and appendix); sets ``model_loss``, ``actor_loss`` and ``value_loss``."""
        cfg = self.cfg
        self.model_loss = self._build_model_loss(part_weights)
        self.actor_loss = self._build_actor_loss()
        self.value_loss = DreamerV3ValueLoss(
            self.critic,
            value_loss="two_hot",
            discount_loss=True,
            num_value_bins=cfg.num_bins,
            actor_loss=self.actor_loss,
            slow_critic_regularization=cfg.slow_critic_regularization,
        )
        loss = DreamerV3Loss(
            self.model_loss,
            self.actor_loss,
            self.value_loss,
            replay_value_loss_weight=cfg.replay_value_loss_weight,
            continuation_horizon=1.0 / (1.0 - cfg.discount),
            lmbda=cfg.lmbda,
        )
        return loss.to(self.device)  # the losses' two-hot bins and return statistics

    def _compile_loss_forwards(self) -> None:
        """Compile the forward of each of the three losses in place (``DreamerV3Loss`` calls them as modules).

        Compiling the three pieces, rather than the whole step, keeps the compile to minutes: at small widths most
        of an eager update is the dispatch of elementwise ops (RMSNorm, SiLU, the categoricals, the two-hot and
        lambda-return arithmetic), which the compiled graphs fuse. A compile failure is raised before a graph runs,
        so the eager re-run of that call sees the actor loss's return statistics unchanged.
        """
        for loss in (self.model_loss, self.actor_loss, self.value_loss):
            loss.forward = compiled_or_eager(loss.forward, f"{type(loss).__name__}.forward")

    def _build_model_loss(self, part_weights: Mapping[str, tuple[slice, float]]) -> PartWeightedModelLoss:
        """The world-model loss: KL-balanced dynamics and representation terms, symlog L2 reconstruction weighted
        per observation part, two-hot reward, continuation."""
        cfg = self.cfg
        model_loss = PartWeightedModelLoss(
            self.parts.world_model,
            part_weights=part_weights,
            lambda_kl=1.0,
            lambda_reco=cfg.lambda_reco,
            lambda_reward=cfg.lambda_reward,
            lambda_continue=cfg.lambda_continue,
            kl_mode="separate",  # KL balancing: dynamics and representation terms with their own weights
            lambda_dynamic=cfg.lambda_dynamic,
            lambda_representation=cfg.lambda_representation,
            unimix=cfg.unimix,
            continue_target_scale=cfg.discount,
            free_bits=cfg.free_bits,
            reco_loss="l2",
            reco_symlog=True,
            reward_two_hot=True,
            num_reward_bins=cfg.num_bins,
            global_average=False,
            # The replay value loss trains the representation too (DreamerV3Loss requires it).
            detach_output=False,
        )
        model_loss.set_keys(pixels=cfg.observation_key, reco_pixels="reco_observation")
        return model_loss

    def _build_actor_loss(self) -> DreamerV3ActorLoss:
        """The actor loss over imagined rollouts, with return normalisation and a TD(lambda) value estimator."""
        cfg = self.cfg
        actor_loss = DreamerV3ActorLoss(
            self.actor,
            self.critic,
            self.imagination_env,
            continuation_model=self.continuation,
            imagination_horizon=cfg.imagination_horizon,
            discount_loss=True,
            entropy_bonus=cfg.entropy_bonus,
            use_reinforce=cfg.use_reinforce,
            return_normalization=True,
            return_normalization_rate=cfg.return_norm_rate,
            return_normalization_quantiles=(cfg.return_norm_low_quantile, cfg.return_norm_high_quantile),
            return_normalization_min_scale=cfg.return_norm_min_scale,
        )
        # gamma = 1: the discount lives in the continuation probabilities (module docstring).
        actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=1.0, lmbda=cfg.lmbda)
        return actor_loss

    def _build_optimizer(self) -> DreamerV3Optimizer:
        """One LaProp + AGC optimiser with three parameter groups (model, actor, critic) that partition the loss's
        parameters exactly once."""
        cfg = self.cfg
        groups = {"model": list(self.parts.world_model.parameters()), "actor": list(self.actor.parameters()),
                  "critic": self._critic_parameters()}
        grouped = [id(p) for params in groups.values() for p in params]
        if len(set(grouped)) != len(grouped) or set(grouped) != {id(p) for p in self.loss.parameters()}:
            raise RuntimeError("DreamerV3 parameter groups must partition the loss parameters exactly once")
        learning_rates = {"model": cfg.model_lr, "actor": cfg.actor_lr, "critic": cfg.critic_lr}
        return DreamerV3Optimizer(
            [{"params": params, "lr": learning_rates[name]} for name, params in groups.items()],
            agc=cfg.agc,
            eps=cfg.optimizer_eps,
            warmup_steps=cfg.lr_warmup_steps,
        )

    def _critic_parameters(self) -> list[torch.nn.Parameter]:
        # After convert_to_functional the online critic's weights live in value_loss.value_model_params (with the
        # two-hot bins as a buffer); the slow critic's copy is a buffer set, never a Parameter.
        return [p for p in self.value_loss.value_model_params.values(True, True) if isinstance(p, torch.nn.Parameter)]

    # ------------------------------------------------------------------------------------------------ acting
    def _acting_policy(self) -> TensorDictSequential:
        obs_key = self.cfg.observation_key
        return TensorDictSequential(
            TensorDictModule(symlog, [obs_key], ["symlog_observation"]),
            TensorDictModule(self.parts.encoder, ["symlog_observation"], ["encoded_latents"]),
            # belief_t = GRU(state_{t-1}, belief_{t-1}, action_{t-1}), state_t ~ posterior(belief_t, embedding_t);
            # zeroed per robot where is_init (an episode starts).
            RSSMStateEstimatorV3(self.parts.prior, self.parts.posterior),
            self.actor,
            TensorDictModule(_carry, ["state", "belief", "action"],
                             [("next", "state"), ("next", "belief"), ("next", "previous_action")]),
        )

    @property
    def collect_policy(self) -> TensorDictModuleBase:
        return self._collect_policy

    @property
    def eval_policy(self) -> TensorDictModuleBase:
        return self._eval_policy

    def env_transforms(self) -> list[Transform]:
        return [
            InitTracker(),
            TensorDictPrimer(
                random=False,
                default_value=0.0,
                expand_specs=True,  # unbatched specs, expanded to the env's [N]
                state=Unbounded(self.sizes.state_dim),
                belief=Unbounded(self.sizes.deter),
                previous_action=Unbounded(self.action_dim),
            ),
        ]

    # ------------------------------------------------------------------------------------------------ replay
    def make_replay_buffer(self) -> SequenceReplayBuffer:
        cfg = self.cfg
        return SequenceReplayBuffer(
            keys=stored_keys(cfg.observation_key),
            storage=LazyTensorStorage(cfg.replay_capacity, ndim=2),
            sampler=RewardCentredSliceSampler(slice_len=cfg.seq_len, reward_fraction=cfg.reward_replay_fraction,
                                              end_key=STREAM_END_KEY, traj_key=None, init_key=None,
                                              strict_length=True),
            dim_extend=1,
            batch_size=cfg.batch_size * cfg.seq_len,
        )

    # ------------------------------------------------------------------------------------------------ learning
    def _prepare(self, batch: TensorDictBase) -> TensorDictBase:
        cfg = self.cfg
        if batch.ndim == 1:
            batch = batch.reshape(-1, cfg.seq_len)
        if batch.ndim != 2:
            raise ValueError(f"expected a [batch, seq_len] replay sample, got batch_size {tuple(batch.batch_size)}")
        sample = batch.select(*stored_keys(cfg.observation_key)).to(self.device)
        is_init = sample.get("is_init").clone()
        is_init[:, 0] = True  # every slice starts from the zero state (no stored latents)
        sample.set("is_init", is_init)
        b, t = sample.batch_size
        sample.set("state", torch.zeros(b, t, self.sizes.state_dim, device=self.device))
        sample.set("belief", torch.zeros(b, t, self.sizes.deter, device=self.device))
        return sample

    def update(self, batch: TensorDictBase) -> Mapping[str, float]:
        sample = self._prepare(batch)
        if self._needs_warmup:
            self.stepper.warmup(sample)
            self._needs_warmup = False
        metrics = self.stepper.step(None, sample)
        self.num_updates += 1
        out = {key: float(value) for key, value in metrics.items() if value.numel() == 1}
        out["loss_total"] = sum(v for k, v in out.items() if k.startswith("loss_"))
        return out

    # ------------------------------------------------------------------------------------------------ diagnostics
    @torch.no_grad()
    def probe_world_model(self, sequences: TensorDictBase, parts: Mapping[str, slice]) -> dict[str, Any]:
        """How much of each part of the observation the world model's latent keeps.

        ``sequences`` are ``[B, T]`` real transitions (an ``env.rollout`` with ``action``, ``is_init`` and
        ``("next", observation_key)``); ``parts`` name slices of the observation's last dim (for the navigation env:
        ``lidar``, ``goal distance``, ``goal angle``, ``prev_action``). Runs the world model's posterior over the
        sequences (from the zero state, as in training) and returns, per part, the R^2 of the decoder's
        reconstruction in symlog space (1: kept exactly; 0: no better than the part's mean) and the posterior-prior KL
        in nats per step (summed over the categoricals, before free bits). A KL near ``free_bits`` with R^2 near 0 for
        the goal is a world model that has not learnt where the goal is (the actor, which sees only the latent,
        cannot steer to it).
        """
        self.parts.world_model.eval()
        try:
            out = self.parts.world_model(self._prepare(sequences))
        finally:
            self.parts.world_model.train()
        target, reco = out["next", "symlog_observation"], out["next", "reco_symlog_observation"]
        width = target.shape[-1]
        report: dict[str, Any] = {"steps": int(target.shape[0] * target.shape[1])}
        for name, part in parts.items():
            if not isinstance(part, slice) or len(range(width)[part]) == 0:
                raise ValueError(f"parts[{name!r}]: must be a non-empty slice of the observation's {width} values")
            t, r = target[..., part], reco[..., part]
            variance = float(t.var())
            mse = float((r - t).pow(2).mean())
            report[name] = {"r2": 1.0 - mse / variance if variance > 0 else float("nan"), "mse": mse,
                            "variance": variance}
        kl, _ = categorical_kl_terms(out["next", "posterior_logits"], out["next", "prior_logits"], free_nats=0.0,
                                     unimix=self.cfg.unimix)
        report["kl_nats"] = float(kl)
        report["free_bits"] = float(self.cfg.free_bits)
        return report

    # ------------------------------------------------------------------------------------------------ state
    def _fingerprint(self) -> dict[str, Any]:
        return {"obs_dim": self.obs_dim, "action_dim": self.action_dim, **dataclasses.asdict(self.sizes),
                "actor": [self.cfg.actor_layers, self.cfg.actor_units],
                "critic": [self.cfg.critic_layers, self.cfg.critic_units]}

    def state_dict(self) -> dict[str, Any]:
        """Networks, slow critic, return-normalisation statistics (all in ``loss``), optimiser and counters."""
        return {
            "algorithm": "dreamerv3",
            "fingerprint": self._fingerprint(),
            "loss": self.loss.state_dict(),
            "stepper": self.stepper.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("algorithm") != "dreamerv3":
            found = state.get("algorithm") if isinstance(state, Mapping) else type(state).__name__
            raise ValueError(f"not a DreamerV3 state dict (algorithm={found!r})")
        mine, theirs = self._fingerprint(), dict(state.get("fingerprint", {}))
        diff = {k: (theirs.get(k), v) for k, v in mine.items() if theirs.get(k) != v}
        if diff:
            raise ValueError("DreamerV3 checkpoint does not match this model, (checkpoint, current): "
                             + ", ".join(f"{k}={a}->{b}" for k, (a, b) in diff.items()))
        try:
            self.loss.load_state_dict(state["loss"], strict=True)
            self.stepper.load_state_dict(state["stepper"])
        except (RuntimeError, KeyError, ValueError) as err:
            raise ValueError(f"DreamerV3 checkpoint could not be loaded: {err}") from err
        self.num_updates = int(state["num_updates"])

    def num_parameters(self) -> dict[str, int]:
        """Trainable parameters per part; ``critic`` is the online critic (the slow critic is a non-trainable
        copy, excluded)."""
        def count(*modules: torch.nn.Module) -> int:
            return sum(p.numel() for m in modules for p in m.parameters() if p.requires_grad)

        parts = self.parts
        counts = {
            "encoder": count(parts.encoder),
            "rssm": count(parts.prior, parts.posterior),
            "decoder": count(parts.decoder),
            "heads": count(parts.reward_net, parts.continuation_net),
            "actor": count(self.actor),
            "critic": sum(p.numel() for p in self._critic_parameters()),
        }
        return {"total": sum(counts.values()), **counts}


def build_dreamerv3(cfg: DreamerV3Config | Mapping | DictConfig, env: EnvBase, device: torch.device | str = "cpu"
                    ) -> DreamerV3:
    """The platform builder: shapes from ``env``'s specs (observation width, unbatched action spec, robots)."""
    cfg = coerce_config(cfg)
    obs_spec = env.observation_spec.get(cfg.observation_key, None) if hasattr(env, "observation_spec") else None
    if obs_spec is None:
        raise ValueError(f"algo.observation_key={cfg.observation_key!r} is not in the env's observation spec "
                         f"(keys: {list(env.observation_spec.keys(True, True))})")
    num_robots = int(env.batch_size.numel()) if len(env.batch_size) else 1
    return DreamerV3(cfg, obs_dim=obs_spec.shape[-1], action_spec=env.action_spec_unbatched, num_robots=num_robots,
                     device=device, observation_slices=getattr(env, "observation_slices", None))
