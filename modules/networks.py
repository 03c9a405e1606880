"""Network builders shared by the model-free baselines (SAC, DDPG, TD3).

Every builder takes its sizes from the env specs (observation width, action spec), never from numbers in a
config: the beam count changes in one place (the env) and flows to every network here.

Keys: observations are read from ``"observation"``, actions written to / read from ``"action"``, critics write
``"state_action_value"`` (TorchRL's default ``ValueOperator`` out key, what ``SACLoss``/``TD3Loss`` read).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhModule, TanhNormal, ValueOperator

__all__ = ["mlp", "deterministic_actor", "tanh_normal_actor", "q_critic", "check_bounded_action_spec"]

OBSERVATION_KEY = "observation"
ACTION_KEY = "action"


def check_bounded_action_spec(action_spec) -> Bounded:
    """Return ``action_spec`` if it is a 1-D :class:`~torchrl.data.Bounded` spec with finite bounds, else raise."""
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"action_spec must be a Bounded spec (continuous actions in [low, high]); got {type(action_spec).__name__}"
        )
    if action_spec.ndim != 1:
        raise ValueError(
            f"action_spec must be unbatched with shape [action_dim]; got shape {tuple(action_spec.shape)}"
        )
    low, high = action_spec.space.low, action_spec.space.high
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
        raise ValueError(f"action_spec bounds must be finite with high > low; got low={low}, high={high}")
    return action_spec


def mlp(in_features: int, out_features: int, hidden: Sequence[int], device: torch.device | str = "cpu") -> MLP:
    """A ReLU MLP ``in_features -> hidden[0] -> ... -> out_features`` with PyTorch's default (Kaiming-uniform)
    Linear initialisation, as in the TD3/SAC reference implementations."""
    if len(hidden) == 0 or any(int(h) <= 0 for h in hidden):
        raise ValueError(f"hidden sizes must be a non-empty list of positive ints; got {list(hidden)}")
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[int(h) for h in hidden],
        activation_class=nn.ReLU,
        device=device,
    )


def deterministic_actor(
    observation_dim: int, action_spec: Bounded, hidden: Sequence[int], device: torch.device | str = "cpu"
) -> TensorDictSequential:
    """The DDPG/TD3 actor ``mu(s)``: an MLP whose output is squashed into ``[low, high]`` of ``action_spec`` by
    :class:`~torchrl.modules.TanhModule` (``low + (high - low) * (tanh(x) + 1) / 2``, so the linear-velocity bound
    ``[0, 1]`` is respected without clipping).

    Reads ``"observation"``, writes ``"param"`` (pre-tanh) and ``"action"``.
    """
    action_spec = check_bounded_action_spec(action_spec)
    net = mlp(observation_dim, action_spec.shape[-1], hidden, device)
    return TensorDictSequential(
        TensorDictModule(net, in_keys=[OBSERVATION_KEY], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=[ACTION_KEY], spec=action_spec),
    )


def tanh_normal_actor(
    observation_dim: int,
    action_spec: Bounded,
    hidden: Sequence[int],
    scale_lb: float = 0.1,
    device: torch.device | str = "cpu",
) -> ProbabilisticActor:
    """The SAC actor ``pi(a|s)``: an MLP giving ``(loc, scale)`` of a Normal squashed by tanh into ``[low, high]``
    (:class:`~torchrl.modules.TanhNormal` with the spec's bounds; the log-prob includes the tanh Jacobian,
    Haarnoja et al. 2018, appendix C). ``scale = biased_softplus_1(x) + scale_lb`` (TorchRL's SAC recipe).

    Reads ``"observation"``, writes ``"loc"``, ``"scale"`` and ``"action"`` (a sample under
    ``ExplorationType.RANDOM``, ``tanh(loc)`` mapped to the bounds under ``DETERMINISTIC``).
    """
    action_spec = check_bounded_action_spec(action_spec)
    net = nn.Sequential(
        mlp(observation_dim, 2 * action_spec.shape[-1], hidden, device),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=scale_lb),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[OBSERVATION_KEY], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=[ACTION_KEY],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )


def q_critic(
    observation_dim: int, action_dim: int, hidden: Sequence[int], device: torch.device | str = "cpu"
) -> ValueOperator:
    """A state-action critic ``Q(s, a)``: an MLP on ``cat(observation, action)`` (TD3 reference layout, Fujimoto
    et al. 2018). Reads ``"observation"`` and ``"action"``, writes ``"state_action_value"`` ``[..., 1]``."""
    return ValueOperator(mlp(observation_dim + action_dim, 1, hidden, device), in_keys=[OBSERVATION_KEY, ACTION_KEY])
