"""DreamerV3 networks for flat (LIDAR) observations, composed from TorchRL 0.15's DreamerV3 parts.

Hafner et al. 2023, "Mastering Diverse Domains through World Models", https://arxiv.org/abs/2301.04104, and
TorchRL's ``sota-implementations/dreamer_v3/dreamer_v3_agent.py`` (whose wiring this follows for vector inputs).

World model (training, input ``[B, T]``; ``o`` = ``observation_key``)::

    ("next", o) --symlog--> ("next","symlog_observation") --encoder--> ("next","encoded_latents")
    RSSMRolloutV3: prior  [state, belief, action] -> ("next", prior_logits | state | belief)   (block GRU)
                   posterior [("next","belief"), ("next","encoded_latents")] -> ("next", posterior_logits | state)
                   zeroes state, belief and action where ``is_init``
    decoder [("next","state"), ("next","belief")] -> ("next","reco_symlog_observation")
            --symexp--> ("next","reco_observation")
    reward head [("next","belief"), ("next","state")] -> ("next","reward_logits") (255-bin two-hot) -> ("next","reward")
    continuation head -> ("next","continue_pred") (a logit)

Imagination (:class:`~torchrl.envs.model_based.DreamerEnv` over a ``WorldModelWrapper``) and acting reuse the very
same prior, reward, continuation and encoder instances (weight sharing by identity, checked in the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import distributions as D
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import DreamerEnv
from torchrl.modules import (
    DreamerV3MLP,
    RSSMPosteriorV3,
    RSSMPriorV3,
    RSSMRolloutV3,
    SymExpTwoHot,
    TanhNormal,
    WorldModelWrapper,
)
from torchrl.objectives.dreamer_v3 import symexp, symlog

from tb3nav.modules.vae import build_observation_decoder, build_observation_encoder

__all__ = [
    "WorldModelSizes",
    "WorldModelParts",
    "build_world_model",
    "build_imagination_env",
    "build_continuation_model",
    "BoundedActorNet",
    "TanhLocTruncatedNormal",
    "POLICY_DISTRIBUTIONS",
    "build_actor",
    "build_critic",
]


@dataclass
class WorldModelSizes:
    """Sizes of the world model (names follow ``danijar/dreamerv3`` ``configs.yaml``).

    Attributes:
        deter: deterministic (GRU) state size, the ``belief``; divisible by ``num_blocks``.
        hidden: hidden width of the RSSM (GRU input projections, prior and posterior MLPs).
        stoch: number of categoricals of the stochastic state.
        classes: classes per categorical (the ``state`` is ``stoch * classes`` one-hots).
        num_blocks: block-diagonal GRU blocks (DreamerV3: 8).
        dynamics_layers, prior_layers, posterior_layers: RSSM depths (DreamerV3: 1, 2 ("imglayers"), 1 ("obslayers")).
        encoder_layers, encoder_units, decoder_layers, decoder_units: the observation MLPs.
        head_layers, head_units: reward and continuation heads.
        num_bins: two-hot bins of the reward (and value) heads, ``symexp(linspace(-20, 20, 255))``.
        unimix: uniform mixture of the categoricals (DreamerV3: 1 %).
        norm_eps: RMSNorm epsilon.
    """

    deter: int = 256
    hidden: int = 256
    stoch: int = 16
    classes: int = 16
    num_blocks: int = 8
    dynamics_layers: int = 1
    prior_layers: int = 2
    posterior_layers: int = 1
    encoder_layers: int = 5
    encoder_units: int = 512
    decoder_layers: int = 5
    decoder_units: int = 512
    head_layers: int = 2
    head_units: int = 256
    num_bins: int = 255
    unimix: float = 0.01
    norm_eps: float = 1e-4

    @property
    def state_dim(self) -> int:
        return self.stoch * self.classes

    @property
    def feature_dim(self) -> int:
        """Width of the model state ``[state, belief]`` read by the decoder, the heads, the actor and the critic."""
        return self.state_dim + self.deter


@dataclass
class WorldModelParts:
    """The world model and the networks that imagination and acting share with it (same instances)."""

    world_model: TensorDictSequential
    encoder: DreamerV3MLP
    prior: RSSMPriorV3
    posterior: RSSMPosteriorV3
    decoder: DreamerV3MLP
    reward_net: DreamerV3MLP
    reward_decoder: SymExpTwoHot
    continuation_net: DreamerV3MLP


def _next(key: NestedKey) -> tuple:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def _build_rssm(action_dim: int, sizes: WorldModelSizes) -> tuple[RSSMPriorV3, RSSMPosteriorV3]:
    """The recurrent state-space model: the prior (block GRU and dynamics predictor) and the posterior."""
    prior = RSSMPriorV3(
        action_shape=(action_dim,),
        action_dim=action_dim,
        hidden_dim=sizes.hidden,
        rnn_hidden_dim=sizes.deter,
        num_categoricals=sizes.stoch,
        num_classes=sizes.classes,
        recurrent_model="block_gru",
        num_blocks=sizes.num_blocks,
        num_layers=sizes.dynamics_layers,
        prior_num_layers=sizes.prior_layers,
        norm_eps=sizes.norm_eps,
        unimix=sizes.unimix,
    )
    posterior = RSSMPosteriorV3(
        hidden_dim=sizes.hidden,
        num_categoricals=sizes.stoch,
        num_classes=sizes.classes,
        rnn_hidden_dim=sizes.deter,
        obs_embed_dim=sizes.encoder_units,
        use_rms_norm=True,
        num_layers=sizes.posterior_layers,
        norm_eps=sizes.norm_eps,
        unimix=sizes.unimix,
    )
    return prior, posterior


def _build_heads(sizes: WorldModelSizes) -> tuple[DreamerV3MLP, SymExpTwoHot, DreamerV3MLP]:
    """The reward head with its two-hot decoder and the continuation head, both reading the model state."""
    # outscale=0: the reward and value heads start predicting exactly 0 (DreamerV3's zero-initialised output layers).
    reward_net = DreamerV3MLP(
        sizes.feature_dim, sizes.num_bins, depth=sizes.head_layers, num_cells=sizes.head_units, outscale=0.0,
        norm_eps=sizes.norm_eps,
    )
    continuation_net = DreamerV3MLP(
        sizes.feature_dim, 1, depth=sizes.head_layers, num_cells=sizes.head_units, norm_eps=sizes.norm_eps
    )
    return reward_net, SymExpTwoHot(sizes.num_bins), continuation_net


def _world_model_sequence(parts: WorldModelParts, observation_key: NestedKey) -> TensorDictSequential:
    """The networks of ``parts`` wired by tensordict keys: observation -> posterior rollout -> reconstruction,
    reward and continuation."""
    M = TensorDictModule
    return TensorDictSequential(
        M(symlog, [_next(observation_key)], [("next", "symlog_observation")]),
        M(parts.encoder, [("next", "symlog_observation")], [("next", "encoded_latents")]),
        # These exact keys select RSSMRolloutV3's tensor fast path (and its compiled scan).
        RSSMRolloutV3(
            M(parts.prior, ["state", "belief", "action"],
              [("next", "prior_logits"), ("next", "state"), ("next", "belief")]),
            M(parts.posterior, [("next", "belief"), ("next", "encoded_latents")],
              [("next", "posterior_logits"), ("next", "state")]),
            reset_key="is_init",
        ),
        M(parts.decoder, [("next", "state"), ("next", "belief")], [("next", "reco_symlog_observation")]),
        M(symexp, [("next", "reco_symlog_observation")], [("next", "reco_observation")]),
        M(parts.reward_net, [("next", "belief"), ("next", "state")], [("next", "reward_logits")]),
        M(parts.reward_decoder, [("next", "reward_logits")], [("next", "reward")]),
        M(parts.continuation_net, [("next", "belief"), ("next", "state")], [("next", "continue_pred")]),
    )


def build_world_model(
    obs_dim: int, action_dim: int, sizes: WorldModelSizes, *, observation_key: NestedKey = "observation"
) -> WorldModelParts:
    """Build the world model of the module docstring from the observation and action sizes."""
    if sizes.deter % sizes.num_blocks:
        raise ValueError(f"deter ({sizes.deter}) must be divisible by num_blocks ({sizes.num_blocks})")
    # Built in this order so that a seed gives the same initial weights as ever.
    encoder = build_observation_encoder(
        obs_dim, depth=sizes.encoder_layers, num_cells=sizes.encoder_units, norm_eps=sizes.norm_eps
    )
    prior, posterior = _build_rssm(action_dim, sizes)
    decoder = build_observation_decoder(
        sizes.feature_dim, obs_dim, depth=sizes.decoder_layers, num_cells=sizes.decoder_units, norm_eps=sizes.norm_eps
    )
    reward_net, reward_decoder, continuation_net = _build_heads(sizes)
    parts = WorldModelParts(None, encoder, prior, posterior, decoder, reward_net, reward_decoder, continuation_net)
    parts.world_model = _world_model_sequence(parts, observation_key)
    return parts


def build_imagination_env(
    parts: WorldModelParts, sizes: WorldModelSizes, action_spec: Bounded, device: torch.device | str = "cpu"
) -> DreamerEnv:
    """A :class:`DreamerEnv` stepping the *shared* prior and reward head; observations are ``state`` and ``belief``.

    ``action_spec`` is the real env's unbatched action spec (the imagined actions come from the same actor).
    """
    M = TensorDictModule
    transition = TensorDictSequential(M(parts.prior, ["state", "belief", "action"], ["_", "state", "belief"]))
    reward = TensorDictSequential(
        M(parts.reward_net, ["belief", "state"], ["reward_logits"]),
        M(parts.reward_decoder, ["reward_logits"], ["reward"]),
    )
    env = DreamerEnv(
        WorldModelWrapper(transition, reward),
        prior_shape=torch.Size([sizes.state_dim]),
        belief_shape=torch.Size([sizes.deter]),
        device=device,
    )
    env.observation_spec = Composite(
        state=Unbounded(sizes.state_dim, device=device), belief=Unbounded(sizes.deter, device=device)
    )
    env.state_spec = env.observation_spec.clone()
    env.action_spec = action_spec.clone().to(device)
    env.reward_spec = Unbounded((1,), device=device)
    return env


def build_continuation_model(parts: WorldModelParts) -> TensorDictSequential:
    """``[belief, state] -> continuation`` (a probability), on the shared continuation head, for imagination."""
    return TensorDictSequential(
        TensorDictModule(parts.continuation_net, ["belief", "state"], ["continue_logits"]),
        TensorDictModule(nn.Sigmoid(), ["continue_logits"], ["continuation"]),
    )


class BoundedActorNet(nn.Module):
    """Actor trunk: ``DreamerV3MLP([belief, state])`` -> pre-tanh ``loc`` and ``scale`` of the actor's distribution.

    ``scale = (max_std - min_std) * sigmoid(s + 2) + min_std`` (DreamerV3's bounded std, 0.1 .. 1.0); both heads
    start with weights x 0.01 (as TorchRL's recipe), so the initial policy is the centre of the action box with
    std ~0.9.
    """

    def __init__(self, feature_dim: int, action_dim: int, *, depth: int, num_cells: int, min_std: float = 0.1,
                 max_std: float = 1.0, norm_eps: float = 1e-4):
        super().__init__()
        if not 0 < min_std < max_std:
            raise ValueError(f"need 0 < policy_min_std < policy_max_std, got {min_std}, {max_std}")
        self.backbone = DreamerV3MLP(feature_dim, None, depth=depth, num_cells=num_cells, norm_eps=norm_eps)
        self.loc_head = nn.Linear(num_cells, action_dim)
        self.scale_head = nn.Linear(num_cells, action_dim)
        with torch.no_grad():
            for head in (self.loc_head, self.scale_head):
                nn.init.trunc_normal_(head.weight, std=0.01 * 1.1368 / num_cells**0.5)
                head.bias.zero_()
        self.min_std, self.max_std = min_std, max_std

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.backbone(belief, state)
        scale = (self.max_std - self.min_std) * torch.sigmoid(self.scale_head(hidden) + 2.0) + self.min_std
        return self.loc_head(hidden), scale


class TanhLocTruncatedNormal(D.Distribution):
    """DreamerV3's ``trunc_normal`` actor (``danijar/dreamerv3`` ``nets.py``, ``Dist``): a normal around
    ``tanh(loc)`` with the unit-box ``scale``, truncated to the box, both mapped affinely onto ``[low, high]``; its
    entropy is analytic, bounded below by that of the smallest std, and its deterministic action is its mode.

    The closed forms of a truncated normal (Burkardt, "The truncated normal distribution"), written out rather than
    TorchRL's ``TruncatedNormal``: that one checks its bounds with data-dependent Python branches, which
    ``torch.export`` (the ONNX export of a deployed policy) cannot trace.
    """

    arg_constraints = {}
    has_rsample = True
    #: keeps the inverse CDF off 0 and 1 (as TorchRL's truncated normal does)
    eps = 1e-6

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, low: torch.Tensor, high: torch.Tensor):
        half = (high - low) / 2
        self.loc, self.scale = low + half * (torch.tanh(loc) + 1), scale * half
        self.low, self.high = low.expand_as(self.loc), high.expand_as(self.loc)
        self._alpha, self._beta = (self.low - self.loc) / self.scale, (self.high - self.loc) / self.scale
        self._cdf_alpha, self._cdf_beta = _std_normal_cdf(self._alpha), _std_normal_cdf(self._beta)
        self._mass = (self._cdf_beta - self._cdf_alpha).clamp_min(self.eps)
        super().__init__(self.loc.shape[:-1], self.loc.shape[-1:], validate_args=False)

    @property
    def support(self):
        return D.constraints.independent(D.constraints.interval(self.low, self.high), 1)

    @property
    def mode(self) -> torch.Tensor:
        return torch.minimum(torch.maximum(self.loc, self.low), self.high)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mode

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> torch.Tensor:
        shape = self._extended_shape(sample_shape)
        uniform = torch.rand(shape, dtype=self.loc.dtype, device=self.loc.device)
        p = (self._cdf_alpha + uniform * self._mass).clamp(self.eps, 1 - self.eps)
        value = self.loc + self.scale * math.sqrt(2) * torch.erfinv(2 * p - 1)
        return torch.minimum(torch.maximum(value, self.low), self.high)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        z = (value - self.loc) / self.scale
        per_dim = -0.5 * z**2 - 0.5 * math.log(2 * math.pi) - self.scale.log() - self._mass.log()
        outside = (value < self.low) | (value > self.high)
        return per_dim.masked_fill(outside, -math.inf).sum(-1)

    def entropy(self) -> torch.Tensor:
        pdf_alpha, pdf_beta = _std_normal_pdf(self._alpha), _std_normal_pdf(self._beta)
        per_dim = (0.5 * math.log(2 * math.pi * math.e) + self.scale.log() + self._mass.log()
                   + (self._alpha * pdf_alpha - self._beta * pdf_beta) / (2 * self._mass))
        return per_dim.sum(-1)


def _std_normal_cdf(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * (1 + torch.erf(x / math.sqrt(2)))


def _std_normal_pdf(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(-0.5 * x**2) / math.sqrt(2 * math.pi)


#: ``algo.policy_dist``: the actor's distribution over its net's (pre-tanh ``loc``, ``scale``).
POLICY_DISTRIBUTIONS = {"tanh_normal": TanhNormal, "trunc_normal": TanhLocTruncatedNormal}


def build_actor(
    sizes: WorldModelSizes, action_spec: Bounded, *, depth: int, num_cells: int, min_std: float = 0.1,
    max_std: float = 1.0, dist: str = "tanh_normal",
) -> ProbabilisticTensorDictSequential:
    """``[state, belief] -> action`` in the spec's box, with ``action_log_prob``: ``dist`` names the distribution
    (:data:`POLICY_DISTRIBUTIONS`) over the net's pre-tanh ``loc`` and unit-box ``scale``.

    ``tanh`` is mapped affinely onto the spec's ``low``/``high`` (the LIDAR env: ``[0, 1] x [-1, 1]``, so the
    linear velocity can never be negative); the deterministic action is ``tanh(loc)`` mapped the same way.
    """
    low, high = action_spec.space.low, action_spec.space.high
    if low.ndim != 1:
        raise ValueError(f"the action spec must be unbatched and 1-D, got shape {tuple(action_spec.shape)}")
    net = BoundedActorNet(sizes.feature_dim, low.shape[-1], depth=depth, num_cells=num_cells, min_std=min_std,
                          max_std=max_std, norm_eps=sizes.norm_eps)
    return ProbabilisticTensorDictSequential(
        TensorDictModule(net, ["state", "belief"], ["loc", "scale"]),
        ProbabilisticTensorDictModule(
            ["loc", "scale"],
            ["action"],
            distribution_class=POLICY_DISTRIBUTIONS[dist],
            distribution_kwargs={"low": low.clone(), "high": high.clone()},
            default_interaction_type=InteractionType.RANDOM,
            return_log_prob=True,
            log_prob_key="action_log_prob",
        ),
    )


def build_critic(sizes: WorldModelSizes, *, depth: int, num_cells: int) -> TensorDictSequential:
    """``[belief, state] -> state_value_logits`` (two-hot, ``num_bins``) ``-> state_value`` (their expectation)."""
    return TensorDictSequential(
        TensorDictModule(
            DreamerV3MLP(sizes.feature_dim, sizes.num_bins, depth=depth, num_cells=num_cells, outscale=0.0,
                         norm_eps=sizes.norm_eps),
            ["belief", "state"],
            ["state_value_logits"],
        ),
        TensorDictModule(SymExpTwoHot(sizes.num_bins), ["state_value_logits"], ["state_value"]),
    )
