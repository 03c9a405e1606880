"""The narrow interface between the one training loop (:mod:`tb3nav.platform.loop`) and an algorithm.

The loop never asks which algorithm it runs. It asks an :class:`Algorithm` for:
- the env transforms it needs (recurrent-state primers, ...), its replay buffer, and its policies;
- how many updates are due per env step (``updates_per_env_step``; the loop keeps an exact running count, so the
  ratio holds whatever the number of parallel robots) and how many random prefill steps come first (after the
  prefill the total update count is ``round((env_steps - prefill_steps) * updates_per_env_step)``);
- one update from one replayed batch, returning detached scalar metrics;
- a state dict holding every network, optimiser, normaliser and counter of its own;
- which top-level entries of that state dict are optimiser state and which are the run's own counters, so that a
  warm start (``train.init_from``) takes another run's networks without them (:meth:`Algorithm.load_warm_start`).

An algorithm is built by a *builder*, ``builder(cfg, env, device) -> Algorithm``, named in its config as
``algo.builder: "package.module:function"``. Shapes come from ``env``'s specs (``env.action_spec_unbatched``,
``env.observation_spec``), never from numbers in the config.
"""

from __future__ import annotations

import abc
import copy
from typing import Any, Mapping

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer
from torchrl.envs import Transform

__all__ = ["Algorithm"]


class Algorithm(abc.ABC):
    """What the training loop needs from an algorithm (SAC, DDPG, TD3, DreamerV3, ...)."""

    #: Updates due per env step (one env step = one robot's transition). Model-free: the UTD ratio; DreamerV3:
    #: ``train_ratio / (batch_size * seq_len)``.
    updates_per_env_step: float = 1.0
    #: Env steps taken with uniformly random actions before the first update (replay prefill).
    prefill_steps: int = 0
    #: Top-level keys of :meth:`state_dict` holding optimiser state: a warm start takes them only when asked to.
    optimizer_state_keys: tuple[str, ...] = ()
    #: Top-level keys of :meth:`state_dict` holding the run's own counters and schedules (update count,
    #: exploration annealing, ...): a warm start never takes them.
    run_state_keys: tuple[str, ...] = ()

    def env_transforms(self) -> list[Transform]:
        """Transforms appended to the batched env before collection and evaluation (e.g. InitTracker and
        TensorDictPrimer for a recurrent state). Called once per env (training and evaluation envs), so it must
        return new transform instances on each call. Default: none."""
        return []

    @abc.abstractmethod
    def make_replay_buffer(self) -> ReplayBuffer:
        """A fresh replay buffer; the loop ``extend``s it with collector batches shaped ``[N, T]`` and passes what
        its ``sample()`` returns to :meth:`update`."""

    @property
    @abc.abstractmethod
    def collect_policy(self) -> TensorDictModuleBase:
        """The exploring policy used for collection (the loop runs it under ``ExplorationType.RANDOM``)."""

    @property
    @abc.abstractmethod
    def eval_policy(self) -> TensorDictModuleBase:
        """The deterministic policy used for evaluation (run under ``ExplorationType.DETERMINISTIC``)."""

    def on_collected(self, batch: TensorDictBase, env_steps: int) -> None:  # noqa: B027 - optional hook
        """Called after each collected batch with the total env steps so far (e.g. to anneal exploration)."""

    @abc.abstractmethod
    def update(self, batch: TensorDictBase) -> Mapping[str, float]:
        """One optimisation update from one replayed batch. Returns detached scalar metrics, keyed without a
        namespace (the loop logs them under ``train/``)."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit-for-bit: networks, target networks, optimisers, normalisers, counters."""

    @abc.abstractmethod
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`; raises a clear error on a mismatch."""

    def load_warm_start(self, state: Mapping[str, Any], *, optimizers: bool = False) -> None:
        """Start from another run's :meth:`state_dict`: its networks (and whatever else is not listed below), its
        optimiser state only with ``optimizers``; the :attr:`run_state_keys` stay this algorithm's own. Goes
        through :meth:`load_state_dict`, so a state of another algorithm or other shapes raises its error."""
        own = self.state_dict()
        keep = self.run_state_keys + (() if optimizers else self.optimizer_state_keys)
        self.load_state_dict({**state, **{key: copy.deepcopy(own[key]) for key in keep if key in own}})

    def num_parameters(self) -> dict[str, int]:
        """Trainable parameter counts: ``{"total": n, <part>: n, ...}``. Default: empty (override)."""
        return {}
