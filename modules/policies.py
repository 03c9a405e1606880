"""A policy wrapper that fixes its exploration type, shared by every algorithm's collection and evaluation policies.

TorchRL modules read the exploration type from a global context (``set_exploration_type``). A policy handed to a
collector or an evaluator should not depend on what the caller's context happens to be (for example, a compiled
learner step can leave the global type at ``DETERMINISTIC``), so each algorithm wraps its policies in
:class:`FixedExplorationPolicy`.

Example:
    >>> eval_policy = FixedExplorationPolicy(actor, ExplorationType.DETERMINISTIC)  # tanh(loc); no added noise
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["FixedExplorationPolicy"]


class FixedExplorationPolicy(TensorDictModuleBase):
    """Runs ``policy`` (sharing its parameters) under ``exploration_type`` whatever the caller's context."""

    def __init__(self, policy: TensorDictModuleBase, exploration_type: ExplorationType):
        super().__init__()
        self.policy, self.exploration_type = policy, exploration_type
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(self.exploration_type):
            return self.policy(tensordict)
