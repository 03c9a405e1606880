"""SAC, DDPG and TD3 as :class:`~tb3nav.platform.algorithm.Algorithm`\\ s, composed from TorchRL's loss objects.

- :class:`SAC`: :class:`~torchrl.objectives.SACLoss` (v2: twin Q, no state-value network; Haarnoja et al. 2018b,
  "Soft Actor-Critic Algorithms and Applications"), auto-tuned temperature alpha (target entropy ``-|A|``),
  TanhNormal actor bounded by the action spec.
- :class:`TD3`: :class:`~torchrl.objectives.TD3Loss` (Fujimoto et al. 2018) with a deterministic TanhModule actor
  and additive Gaussian (or Ornstein-Uhlenbeck) exploration. **DDPG is this class with options** (as in
  Stable-Baselines3): one critic, no target-policy smoothing (``policy_noise=0``), actor delay 1, OU noise, and the
  DDPG learning rates / tau (``conf/algo/ddpg.yaml``). With those options ``TD3Loss`` computes exactly DDPG's
  losses (Lillicrap et al. 2016: target actor + target critic, ``y = r + gamma * Q'(s', mu'(s'))``); the test
  suite checks it against :class:`~torchrl.objectives.DDPGLoss` numerically.

Both use one target updater, :class:`~torchrl.objectives.SoftUpdate` with the configured ``tau``, and a one-step
TD(0) value estimator (``make_value_estimator(ValueEstimators.TD0, gamma=...)``), which bootstraps on
``("next", "terminated")`` only (a timeout is truncated, not terminal).

Networks: two hidden layers (400, 300) with ReLU for the actor and every critic; critics take
``cat(observation, action)``. Observation width and action bounds come from the env specs.

Parameter counts vs the study
-----------------------------
With ``D = beams + 4`` observation features (14 for 10 beams, 364 for 360) and ``A = 2`` actions, one (400, 300)
layer stack costs ``400 D + 120 700`` weights and biases before its head; per network:

- deterministic actor (A outputs): ``400 D + 121 302`` (126 902 / 266 902 for D = 14 / 364);
- SAC actor (2A outputs, loc and scale): ``400 D + 121 904`` (127 504 / 267 504);
- Q critic (input D + A): ``400 D + 121 801`` (127 401 / 267 401);
- V critic (SAC v1 only): ``400 D + 121 001`` (126 601 / 266 601).

The study's numbers count the target networks too (the 10 -> 360 beam difference, 350 x 400 weights per network
whose first layer sees the observation, gives the number of such networks: SAC 5, DDPG 4, TD3 6):

- TD3 763 408 / 1 603 408 = actor + 2 Q + their three targets. This implementation gives exactly the same:
  ``num_parameters()["total_with_targets"]`` (trainable alone: 381 704 / 801 704).
- SAC 635 508 / 1 335 508 = SAC *v1*: actor + 2 Q + V + target V (no target Q). We use SAC v2 (TorchRL's
  default, no V network, target twin Q instead): trainable actor + 2 Q + log-alpha = 382 307 / 802 307, with the
  two target Q nets 637 109 / 1 337 109; the v1 count is reproduced by replacing the 2 target Q by V + target V
  (2 x 126 601 instead of 2 x 127 401, and no alpha), i.e. exactly 1 601 fewer.
- DDPG 514 406 / 1 074 406 = actor + Q + their targets, each with LayerNorm after both hidden layers
  (2 x (400 + 300) per net) and the critic taking the action through a separate ``Linear(A, 300)`` added at the
  second layer (the widely copied PyTorch DDPG tutorial layout): actor 122 702 + 400 D, critic 123 301 + 400 D.
  Ours is the plain TD3-style layout the issue prescribes (no LayerNorm, action concatenated at the input):
  254 303 / 534 303 trainable, 508 606 / 1 068 606 with targets, i.e. 5 800 fewer (4 x 1 400 LayerNorm
  parameters + 2 x 100 from the action path) at both beam counts.

Example:
    >>> from tb3nav.modules.model_free import SACConfig, build_sac
    >>> algo = build_sac(SACConfig(), env, "cpu")          # env: observation [N, D], action Bounded [N, 2]
    >>> rb = algo.make_replay_buffer(); rb.extend(collected)  # [N, T] batches are flattened on extend
    >>> metrics = algo.update(rb.sample())                  # {"loss_actor": ..., "loss_qvalue": ..., ...}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import InitTracker, Transform
from torchrl.envs.utils import ExplorationType
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule
from torchrl.objectives import SACLoss, SoftUpdate, TD3Loss, ValueEstimators

from tb3nav.modules.networks import (
    ACTION_KEY,
    OBSERVATION_KEY,
    check_bounded_action_spec,
    deterministic_actor,
    q_critic,
    tanh_normal_actor,
)
from tb3nav.modules.policies import FixedExplorationPolicy
from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.config import AlgoConfig, as_schema, require, require_int

__all__ = [
    "ExplorationConfig",
    "SACConfig",
    "TD3Config",
    "TransitionReplayBuffer",
    "SAC",
    "TD3",
    "build_sac",
    "build_td3",
]

LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")
EXPLORATION_KINDS = ("gaussian", "ou")
#: What one stored transition holds (everything the losses read; policy intermediates such as loc/scale/param
#: and collector bookkeeping are dropped to keep the 100k-transition buffer small).
TRANSITION_KEYS = (
    OBSERVATION_KEY,
    ACTION_KEY,
    ("next", OBSERVATION_KEY),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)


# --------------------------------------------------------------------------------------------------- configs
@dataclass
class OffPolicyConfig(AlgoConfig):
    """Fields shared by the off-policy actor-critics (SAC, TD3, DDPG), with the study's common values.

    Attributes:
        actor_hidden / critic_hidden: hidden layer widths (ReLU; the study: 400, 300).
        gamma: discount (the study: 0.99).
        batch_size / replay_size: sampled minibatch size and replay capacity in transitions (the study: 128, 100,000).
        num_critics: Q networks (2: clipped double-Q; DDPG: 1).
        loss_function: critic regression loss.
        prefill_steps: env steps of uniformly random actions before the first update. 1,000 is about 8 minibatches
            of 128, so the first updates do not replay a handful of transitions many times; with 8 robots that is
            125 steps each, under one 300-step episode, so learning starts early in a ~100k-step run (TD3's
            reference uses 25k for 1M-step MuJoCo runs, i.e. a similar 1-2.5 % of the budget).
        updates_per_env_step: gradient updates per env step (UTD ratio).
    """

    actor_hidden: list[int] = field(default_factory=lambda: [400, 300])
    critic_hidden: list[int] = field(default_factory=lambda: [400, 300])
    gamma: float = 0.99
    batch_size: int = 128
    replay_size: int = 100_000
    num_critics: int = 2
    loss_function: str = "l2"
    prefill_steps: int = 1_000
    updates_per_env_step: float = 1.0
    #: ``debug``: networks and buffers small enough for a whole CI run in seconds (``train.algo_preset=debug``).
    presets: dict[str, Any] = field(default_factory=lambda: {"debug": {
        "actor_hidden": [32, 32], "critic_hidden": [32, 32], "batch_size": 32, "replay_size": 2000,
        "prefill_steps": 64}})

    def validate(self) -> "OffPolicyConfig":
        """Raise :class:`tb3nav.platform.config.ConfigError` naming the first invalid field."""
        for name in ("actor_lr", "critic_lr", "updates_per_env_step"):
            _require_positive(name, getattr(self, name))
        for name in ("batch_size", "replay_size", "num_critics"):
            require_int(f"algo.{name}", getattr(self, name), 1)
        require(0.0 < self.tau <= 1.0, "algo.tau", self.tau, "it must be in (0, 1]")
        require(0.0 <= self.gamma <= 1.0, "algo.gamma", self.gamma, "it must be in [0, 1]")
        require_int("algo.prefill_steps", self.prefill_steps, 0)
        require(self.loss_function in LOSS_FUNCTIONS, "algo.loss_function", self.loss_function,
                f"allowed values are {', '.join(LOSS_FUNCTIONS)}")
        require(self.batch_size <= self.replay_size, "algo.batch_size", self.batch_size,
                f"it must be <= algo.replay_size ({self.replay_size})")
        return self


def _require_positive(name: str, value: float) -> None:
    require(value > 0, f"algo.{name}", value, "it must be > 0")


@dataclass
class SACConfig(OffPolicyConfig):
    """SAC hyperparameters (defaults: the study's); shared fields in :class:`OffPolicyConfig`.

    Attributes:
        actor_lr / critic_lr / alpha_lr: Adam learning rates (the study: 3e-4 / 3e-4; alpha as in Haarnoja 2018b).
        tau: Polyak factor of the target critics (the study: 0.001).
        reward_scale: rewards are multiplied by this in the update (Haarnoja et al. 2018a, sec. 5.2; the study: 2).
            SACLoss has no such option, so ``update`` scales ``("next", "reward")`` of its copy of the batch;
            the replay buffer and all logged returns stay unscaled.
        alpha_init: initial temperature; ``fixed_alpha`` freezes it. target_entropy: ``None`` = ``-|A|``
            (Haarnoja 2018b), else the given value.
        actor_scale_lb: lower bound of the pre-tanh Normal's scale (TorchRL's SAC recipe uses 0.1).
    """

    name: str = "sac"
    builder: str = "tb3nav.modules.model_free:build_sac"
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    tau: float = 0.001
    reward_scale: float = 2.0
    alpha_init: float = 1.0
    fixed_alpha: bool = False
    target_entropy: float | None = None
    actor_scale_lb: float = 0.1

    def validate(self) -> "SACConfig":
        super().validate()
        for name in ("alpha_lr", "alpha_init", "reward_scale", "actor_scale_lb"):
            _require_positive(name, getattr(self, name))
        return self


@dataclass
class ExplorationConfig:
    """Exploration noise of a deterministic actor (DDPG/TD3), in action units of the env's action spec.

    Attributes:
        kind: ``"gaussian"`` (i.i.d. ``N(0, sigma^2)`` per step; TD3) or ``"ou"`` (Ornstein-Uhlenbeck, reset at
            each episode start; DDPG, Lillicrap et al. 2016).
        sigma: Gaussian std, or the OU diffusion sigma.
        ou_theta / ou_dt: OU mean reversion and time step (Lillicrap et al.: theta 0.15, sigma 0.2).
        annealing_steps: env steps over which the noise scale goes linearly from 1 to ``final_scale``;
            0 keeps it constant.
        final_scale: noise multiplier reached after ``annealing_steps``.
    """

    kind: str = "gaussian"
    sigma: float = 0.1
    ou_theta: float = 0.15
    ou_dt: float = 1e-2
    annealing_steps: int = 0
    final_scale: float = 1.0

    def validate(self) -> "ExplorationConfig":
        require(self.kind in EXPLORATION_KINDS, "algo.exploration.kind", self.kind,
                f"allowed values are {', '.join(EXPLORATION_KINDS)}")
        require(self.sigma >= 0, "algo.exploration.sigma", self.sigma, "it must be >= 0")
        require_int("algo.exploration.annealing_steps", self.annealing_steps, 0)
        require(0.0 <= self.final_scale <= 1.0, "algo.exploration.final_scale", self.final_scale,
                "it must be in [0, 1]")
        return self


@dataclass
class TD3Config(OffPolicyConfig):
    """TD3 hyperparameters (defaults: the study's TD3); DDPG is this schema with DDPG options (``ddpg.yaml``).
    Shared fields in :class:`OffPolicyConfig` (``num_critics``: 2 = clipped double-Q for TD3, 1 for DDPG).

    Attributes:
        actor_lr / critic_lr: Adam learning rates (TD3 1e-3 / 1e-3; DDPG 1e-4 / 1e-3).
        tau: Polyak factor of the target actor and critics (TD3 0.005, DDPG 0.001).
        policy_noise / noise_clip: target-policy smoothing noise std and clip (TD3 0.2 / 0.5; DDPG 0 / 0).
        actor_delay: critic updates per actor + target update (TD3 2; DDPG 1).
        exploration: collection noise (TD3: Gaussian 0.1; DDPG: OU).
    """

    name: str = "td3"
    builder: str = "tb3nav.modules.model_free:build_td3"
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    actor_delay: int = 2
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)

    def validate(self) -> "TD3Config":
        super().validate()
        require_int("algo.actor_delay", self.actor_delay, 1)
        require(self.policy_noise >= 0, "algo.policy_noise", self.policy_noise, "it must be >= 0")
        require(self.noise_clip >= 0, "algo.noise_clip", self.noise_clip, "it must be >= 0")
        self.exploration.validate()
        return self


def _as_schema(cfg: Any, schema: type) -> Any:
    """``cfg`` (a ``schema`` instance, a DictConfig or a mapping) as a validated ``schema`` instance."""
    return as_schema(cfg, schema, "algo")


# ------------------------------------------------------------------------------------------------ shared parts
class TransitionReplayBuffer(TensorDictReplayBuffer):
    """A uniform replay buffer of single transitions whose :meth:`extend` accepts collector batches of any batch
    shape (``[N, T]`` from a batched env): they are flattened to ``[N * T]`` and reduced to
    :data:`TRANSITION_KEYS` before storage (a missing key is a ``KeyError`` naming it).

    Example:
        >>> rb = TransitionReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=128)
        >>> rb.extend(collector_batch)  # [8, 125] -> 1000 transitions
        >>> batch = rb.sample()          # [128]
    """

    def extend(self, tensordicts: TensorDictBase, *args, **kwargs):
        flat = tensordicts.reshape(-1).select(*TRANSITION_KEYS, strict=True)
        return super().extend(flat, *args, **kwargs)


def _trainable(params) -> list[torch.Tensor]:
    """The parameters of a loss module's ``*_params`` TensorDict (it also holds buffers, e.g. TanhModule bounds)."""
    return [p for p in params.values(include_nested=True, leaves_only=True) if p.requires_grad]


def _adam(params: list[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam (Kingma & Ba 2015) with PyTorch's fused kernel: the update of the per-tensor loop in one kernel per step
    (equal to it within float rounding, which tests/test_model_free.py checks)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def _numel(params) -> int:
    return sum(p.numel() for p in _trainable(params))


def _make_critics(cfg, observation_dim: int, action_dim: int, device) -> list:
    """``cfg.num_critics`` independently initialised Q networks (TorchRL's loss would otherwise expand one module
    and resample the copies uniformly between each tensor's min and max)."""
    return [q_critic(observation_dim, action_dim, cfg.critic_hidden, device) for _ in range(cfg.num_critics)]


def _critic_argument(critics: list):
    # TensorDict.from_modules on a one-element list returns expanded non-leaf tensors (not optimisable), so a
    # single critic is passed as a module; `_restore_single_critic_init` then undoes the loss's resampling.
    return critics if len(critics) > 1 else critics[0]


def _restore_single_critic_init(loss, critics: list) -> None:
    """Copy the lone critic's own initialisation into the loss (call before building the target updater, which
    then copies it into the target)."""
    if len(critics) == 1:
        own = TensorDict.from_module(critics[0]).data.unsqueeze(0)
        loss.qvalue_network_params.data.copy_(own)


def _env_dims(env) -> tuple[int, Any]:
    """(observation width, unbatched Bounded action spec) from the env's specs."""
    obs_spec = env.observation_spec.get(OBSERVATION_KEY, None)
    if obs_spec is None:
        raise ValueError(
            f"env.observation_spec has no {OBSERVATION_KEY!r} entry; keys: {list(env.observation_spec.keys())}"
        )
    return int(obs_spec.shape[-1]), check_bounded_action_spec(env.action_spec_unbatched)


class _ModelFreeAlgorithm(Algorithm):
    """What SAC and TD3/DDPG share: the actor-critic setup, the replay buffer, the evaluation policy, checkpointing
    and parameter counts.

    The setup builds, in this order, the actor (:meth:`_build_actor`), ``cfg.num_critics`` Q networks, the TorchRL
    loss (:meth:`_build_loss`) with a TD(0) value estimator, the Polyak target updater and one Adam per part
    (``actor``, ``critic``). Subclasses say only what differs: those two builders, ``update`` and
    ``collect_policy``.
    """

    cfg: SACConfig | TD3Config
    loss: Any
    optimizers: dict[str, torch.optim.Optimizer]
    optimizer_state_keys = ("optimizers",)
    run_state_keys = ("num_updates", "exploration", "last_actor_loss")  # a warm start keeps its own

    def __init__(self, cfg, observation_dim: int, action_spec, device) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.observation_dim = observation_dim
        self.action_spec = action_spec.to(self.device)
        self.action_dim = int(action_spec.shape[-1])
        self.prefill_steps = int(cfg.prefill_steps)
        self.updates_per_env_step = float(cfg.updates_per_env_step)
        self.num_updates = 0
        self.actor = self._build_actor()
        critics = _make_critics(cfg, observation_dim, self.action_dim, self.device)
        self.loss = self._build_loss(_critic_argument(critics))
        # One-step TD targets, bootstrapping on ("next", "terminated") only (a timeout is truncated, not terminal).
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        _restore_single_critic_init(self.loss, critics)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        self.optimizers = {
            "actor": _adam(_trainable(self.loss.actor_network_params), lr=cfg.actor_lr),
            "critic": _adam(_trainable(self.loss.qvalue_network_params), lr=cfg.critic_lr),
        }
        self._eval_policy = FixedExplorationPolicy(self.actor, ExplorationType.DETERMINISTIC)

    def _build_actor(self) -> TensorDictModuleBase:
        """The policy network: reads ``"observation"``, writes ``"action"`` within the action spec's bounds."""
        raise NotImplementedError

    def _build_loss(self, critic) -> Any:
        """The TorchRL LossModule over ``self.actor`` and ``critic`` (a module, or a list of independent ones)."""
        raise NotImplementedError

    def _loss_arguments(self, critic) -> dict[str, Any]:
        """The arguments SACLoss and TD3Loss share: networks, critic count and regression loss, action bounds, and
        target critics (updated by ``target_updater``)."""
        return {"actor_network": self.actor, "qvalue_network": critic, "num_qvalue_nets": self.cfg.num_critics,
                "loss_function": self.cfg.loss_function, "action_spec": self.action_spec, "delay_qvalue": True}

    def make_replay_buffer(self) -> ReplayBuffer:
        return TransitionReplayBuffer(
            storage=LazyTensorStorage(self.cfg.replay_size, device=self.device),
            batch_size=self.cfg.batch_size,
        )

    @property
    def eval_policy(self) -> TensorDictModuleBase:
        return self._eval_policy  # SAC: tanh(loc) mapped to the bounds; TD3/DDPG: the actor without noise

    def _exploration_state(self) -> dict[str, Any]:
        return {}

    def _load_exploration_state(self, state: Mapping[str, Any]) -> None:
        pass

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {
            "algorithm": type(self).__name__,
            "name": self.cfg.name,
            "observation_dim": self.observation_dim,
            "action_dim": self.action_dim,
            "num_updates": self.num_updates,
            "loss": self.loss.state_dict(),  # actor, critics, target copies, log-alpha, target entropy
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "exploration": self._exploration_state(),
            **self._extra_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        required = ("algorithm", "name", "observation_dim", "action_dim", "num_updates", "loss", "optimizers")
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(
                f"{type(self).__name__} state dict is missing {missing}; is it a checkpoint of this algorithm?"
            )
        expected = {
            "algorithm": type(self).__name__,
            "name": self.cfg.name,
            "observation_dim": self.observation_dim,
            "action_dim": self.action_dim,
        }
        for key, value in expected.items():
            if state[key] != value:
                raise ValueError(f"checkpoint {key}={state[key]!r} does not match this run's {key}={value!r}")
        own = self.loss.state_dict()
        if set(own) != set(state["loss"]):
            diff = sorted(set(own) ^ set(state["loss"]))
            raise ValueError(f"checkpoint loss-module entries differ from this {self.cfg.name}'s: {diff[:8]}")
        bad = [(k, tuple(v.shape), tuple(own[k].shape)) for k, v in state["loss"].items() if v.shape != own[k].shape]
        if bad:
            raise ValueError(f"checkpoint tensor shapes (name, checkpoint, this run) do not match: {bad[:8]}")
        if set(state["optimizers"]) != set(self.optimizers):
            raise ValueError(
                f"checkpoint optimizers {sorted(state['optimizers'])} do not match {sorted(self.optimizers)}"
            )
        self.loss.load_state_dict(state["loss"])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        self._load_exploration_state(state.get("exploration", {}))
        self._load_extra_state(state)
        self.num_updates = int(state["num_updates"])

    def num_parameters(self) -> dict[str, int]:
        """``total`` (= ``trainable``): actor + critics [+ log-alpha]; ``target``: the Polyak target copies (not
        trainable); ``total_with_targets``: what the study counted."""
        actor = _numel(self.loss.actor_network_params)
        critic = _numel(self.loss.qvalue_network_params)  # all Q nets, stacked along a leading dim
        target = 0  # target copies of the trainable tensors (they do not require grad themselves)
        for name, delayed in (("actor_network", self.loss.delay_actor), ("qvalue_network", self.loss.delay_qvalue)):
            if delayed:
                source = getattr(self.loss, f"{name}_params")
                target_params = getattr(self.loss, f"target_{name}_params")
                target += sum(
                    target_params.get(key).numel()
                    for key, p in source.items(include_nested=True, leaves_only=True)
                    if p.requires_grad
                )
        counts = {"actor": actor, "critic": critic}
        log_alpha = getattr(self.loss, "log_alpha", None)
        if isinstance(log_alpha, torch.nn.Parameter):
            counts["alpha"] = log_alpha.numel()
        total = sum(counts.values())
        return {"total": total, "trainable": total, **counts, "target": target, "total_with_targets": total + target}


# ------------------------------------------------------------------------------------------------------- SAC
class SAC(_ModelFreeAlgorithm):
    """Soft Actor-Critic (v2, auto-tuned alpha) on :class:`~torchrl.objectives.SACLoss`.

    Args:
        cfg: a :class:`SACConfig`.
        observation_dim: width of ``"observation"``.
        action_spec: unbatched Bounded action spec (the TanhNormal's bounds and the target entropy's size).
        device: where networks, optimisers and the replay storage live.

    Keys: reads ``"observation"``, writes ``"action"`` (+ ``"loc"``, ``"scale"``); ``update`` reads
    :data:`TRANSITION_KEYS`. ``update`` returns ``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``,
    ``entropy`` and ``td_error`` (mean |Q - target| over the batch, max over the critics).
    """

    def __init__(self, cfg: SACConfig, observation_dim: int, action_spec, device) -> None:
        super().__init__(cfg, observation_dim, action_spec, device)
        if not cfg.fixed_alpha:
            self.optimizers["alpha"] = _adam([self.loss.log_alpha], lr=cfg.alpha_lr)

    def _build_actor(self) -> TensorDictModuleBase:
        cfg = self.cfg
        return tanh_normal_actor(self.observation_dim, self.action_spec, cfg.actor_hidden, cfg.actor_scale_lb,
                                 self.device)

    def _build_loss(self, critic) -> SACLoss:
        cfg = self.cfg
        return SACLoss(
            **self._loss_arguments(critic),
            alpha_init=cfg.alpha_init,
            fixed_alpha=cfg.fixed_alpha,
            # "auto": -|A| (Haarnoja et al. 2018b, sec. 5).
            target_entropy="auto" if cfg.target_entropy is None else float(cfg.target_entropy),
        )

    @property
    def collect_policy(self) -> TensorDictModuleBase:
        return self.actor  # samples under ExplorationType.RANDOM (the loop's collection context)

    def update(self, batch: TensorDictBase) -> Mapping[str, float]:
        batch = batch.to(self.device).copy()
        # Reward scale (Haarnoja 2018a sec. 5.2): SACLoss has no option for it, so scale this copy only.
        batch.set(("next", "reward"), batch.get(("next", "reward")) * self.cfg.reward_scale)
        losses = self.loss(batch)
        # The three terms touch disjoint parameters (the actor loss sees detached critics, the critic targets are
        # computed without grad, the alpha loss sees a detached log-prob), so one backward followed by the
        # critic, actor and alpha steps equals three separate updates from the same pre-update parameters
        # (as in the authors' softlearning code).
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        (losses["loss_qvalue"] + losses["loss_actor"] + losses["loss_alpha"]).backward()
        self.optimizers["critic"].step()
        self.optimizers["actor"].step()
        if "alpha" in self.optimizers:
            self.optimizers["alpha"].step()
        self.target_updater.step()
        self.num_updates += 1
        # Detached 0-d tensors, not floats: no host-device sync per metric per update (the loop averages them).
        metrics = {key: losses[key].detach() for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")}
        metrics["td_error"] = batch.get("td_error").mean()
        return metrics


# ----------------------------------------------------------------------------------------------- TD3 / DDPG
class TD3(_ModelFreeAlgorithm):
    """TD3 on :class:`~torchrl.objectives.TD3Loss`; with ``num_critics=1, policy_noise=0, actor_delay=1`` and OU
    exploration it is DDPG (``conf/algo/ddpg.yaml``): one class, variants are options.

    Args:
        cfg: a :class:`TD3Config`.
        observation_dim: width of ``"observation"``.
        action_spec: unbatched Bounded action spec (TanhModule bounds, exploration projection, the clamp of the
            smoothed target action).
        device: where networks, optimisers and the replay storage live.

    Keys: the actor reads ``"observation"`` and writes ``"param"``, ``"action"``; OU exploration reads
    ``"is_init"`` (from the :class:`~torchrl.envs.InitTracker` in :meth:`env_transforms`) and carries its state in
    ``"_ou_prev_noise"`` / ``"_ou_steps"``. ``update`` returns ``loss_qvalue``, ``q_value``, ``target_value``,
    ``loss_actor`` (of the latest actor update) and ``actor_updated`` (1.0 on actor-update steps).
    """

    def __init__(self, cfg: TD3Config, observation_dim: int, action_spec, device) -> None:
        super().__init__(cfg, observation_dim, action_spec, device)
        self.exploration = self._make_exploration(cfg.exploration)
        self._collect_policy = TensorDictSequential(self.actor, self.exploration)
        self.last_actor_loss = float("nan")

    def _build_actor(self) -> TensorDictModuleBase:
        return deterministic_actor(self.observation_dim, self.action_spec, self.cfg.actor_hidden, self.device)

    def _build_loss(self, critic) -> TD3Loss:
        cfg = self.cfg
        return TD3Loss(
            **self._loss_arguments(critic),
            policy_noise=cfg.policy_noise,  # target-policy smoothing (Fujimoto et al. 2018, sec. 5.3)
            noise_clip=cfg.noise_clip,
            delay_actor=True,  # the target actor of TD3 and DDPG
        )

    def _make_exploration(self, exp: ExplorationConfig) -> TensorDictModuleBase:
        if exp.kind == "gaussian":
            # noise = N(0, sigma^2) * scale, then projected onto the spec (TD3: sigma 0.1 of a unit-scale action).
            return AdditiveGaussianModule(
                spec=self.action_spec,
                sigma_init=1.0,
                sigma_end=float(exp.final_scale),
                annealing_num_steps=max(exp.annealing_steps, 1),
                mean=0.0,
                std=float(exp.sigma),
                device=self.device,
            )
        return OrnsteinUhlenbeckProcessModule(
            spec=self.action_spec.clone(),
            eps_init=1.0,
            eps_end=float(exp.final_scale),
            annealing_num_steps=max(exp.annealing_steps, 1),
            theta=float(exp.ou_theta),
            sigma=float(exp.sigma),
            dt=float(exp.ou_dt),
            safe=True,  # project the noisy action onto the spec
            device=self.device,
        )

    def env_transforms(self) -> list[Transform]:
        # OU noise restarts at each episode start, which it reads from "is_init".
        return [InitTracker()] if self.cfg.exploration.kind == "ou" else []

    @property
    def collect_policy(self) -> TensorDictModuleBase:
        return self._collect_policy

    def on_collected(self, batch: TensorDictBase, env_steps: int) -> None:
        """Set the noise scale for ``env_steps`` (closed form of the modules' linear ``step`` annealing, so it is
        exact whatever the batch size and after a resume)."""
        exp = self.cfg.exploration
        if exp.annealing_steps == 0:
            return
        fraction = min(env_steps / exp.annealing_steps, 1.0)
        scale = 1.0 - (1.0 - exp.final_scale) * fraction
        buffer = self.exploration.sigma if exp.kind == "gaussian" else self.exploration.eps
        buffer.fill_(scale)

    def _exploration_state(self) -> dict[str, Any]:
        return self.exploration.state_dict()

    def _load_exploration_state(self, state: Mapping[str, Any]) -> None:
        self.exploration.load_state_dict(state)

    def _extra_state(self) -> dict[str, Any]:
        return {"last_actor_loss": float(self.last_actor_loss)}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.last_actor_loss = float(state.get("last_actor_loss", float("nan")))

    def update(self, batch: TensorDictBase) -> Mapping[str, float]:
        batch = batch.to(self.device)
        loss_qvalue, info = self.loss.value_loss(batch)
        self.optimizers["critic"].zero_grad(set_to_none=True)
        loss_qvalue.backward()
        self.optimizers["critic"].step()
        # Delayed policy update (Fujimoto et al. 2018, sec. 5.2): the actor and the targets move every
        # `actor_delay` critic updates, the actor against the freshly updated critic.
        actor_updated = self.num_updates % self.cfg.actor_delay == 0
        if actor_updated:
            loss_actor, _ = self.loss.actor_loss(batch)
            self.optimizers["actor"].zero_grad(set_to_none=True)
            loss_actor.backward()
            self.optimizers["actor"].step()
            self.target_updater.step()
            self.last_actor_loss = loss_actor.detach()
        self.num_updates += 1
        return {
            "loss_qvalue": loss_qvalue.detach(),
            "loss_actor": self.last_actor_loss,
            "q_value": info["pred_value"].detach().mean(),
            "target_value": info["target_value"].detach().mean(),
            "actor_updated": float(actor_updated),
        }


# --------------------------------------------------------------------------------------------------- builders
def build_sac(cfg: Any, env, device: torch.device | str = "cpu") -> SAC:
    """Build :class:`SAC` from ``cfg`` (SACConfig / DictConfig / mapping) with shapes from ``env``'s specs."""
    cfg = _as_schema(cfg, SACConfig)
    observation_dim, action_spec = _env_dims(env)
    return SAC(cfg, observation_dim, action_spec, device)


def build_td3(cfg: Any, env, device: torch.device | str = "cpu") -> TD3:
    """Build :class:`TD3` (or DDPG, by options) from ``cfg`` with shapes from ``env``'s specs."""
    cfg = _as_schema(cfg, TD3Config)
    observation_dim, action_spec = _env_dims(env)
    return TD3(cfg, observation_dim, action_spec, device)

