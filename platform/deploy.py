"""Deployable policies: the trained env's observation pipeline and an algorithm's evaluation policy as one
``nn.Module`` with plain tensors in and out, for ``torch.jit.trace`` and ``torch.onnx.export``.

Inputs, per control step (``B`` robots, usually 1):

- ``ranges`` ``[B, beams]`` raw LIDAR ranges in metres at the trained beams (inf and NaN read as ``range_max``, then
  clipped to ``[range_min, range_max]``, as the env does: :class:`tb3nav.envs.observation.ObservationPipeline`);
- ``goal`` ``[B, 2]`` goal distance (m) and angle (rad, counter-clockwise from the heading, in [−π, π));
- ``prev_action`` ``[B, 2]`` the previous action in the env's box (zeros at an episode's start);
- recurrent policies only: ``is_init`` ``[B, 1]`` bool (true at an episode's first step), ``state`` ``[B, S]`` the
  latent state (the :attr:`RecurrentPolicy.state_layout` entries side by side; zeros initially) and ``noise``
  ``[B, K]`` uniform [0, 1) draws (see below).

Outputs: ``action`` ``[B, 2]`` in the env's box, ``velocity`` ``[B, 2]`` linear (m/s) and angular (rad/s) velocity,
and for recurrent policies ``next_state`` ``[B, S]``, the ``state`` of the next call.

Which entries are the state comes from the algorithm's own ``TensorDictPrimer`` (the transform that gives the
collector its recurrent state) and the policy's ``("next", key)`` outputs, so no algorithm is named here. A policy
that samples inside its deterministic mode (DreamerV3's posterior draws its categorical latent with ``torch.rand``
even then) gets those draws from the ``noise`` input instead, through a :class:`~torch.overrides.TorchFunctionMode`:
given the same uniforms, the exported file computes exactly what the eager policy computes, and ONNX Runtime, which
has no access to torch's generator, stays reproducible. Any other random call inside the policy is an error.
"""

from __future__ import annotations

import contextlib
import copy
import math
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.overrides import TorchFunctionMode
from torchrl.envs import InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tb3nav.envs.observation import ObservationPipeline

__all__ = ["DeployablePolicy", "StatelessPolicy", "RecurrentPolicy", "deployable_policy", "RANDOM_FUNCTIONS"]

#: torch's sampling calls; inside a deployed policy only ``torch.rand`` is allowed (served from ``noise``).
RANDOM_FUNCTIONS = frozenset({
    torch.rand, torch.randn, torch.randint, torch.randperm, torch.rand_like, torch.randn_like, torch.randint_like,
    torch.bernoulli, torch.multinomial, torch.normal, torch.poisson,
    torch.Tensor.uniform_, torch.Tensor.normal_, torch.Tensor.bernoulli_, torch.Tensor.random_,
    torch.Tensor.exponential_, torch.Tensor.geometric_, torch.Tensor.cauchy_, torch.Tensor.log_normal_,
})


class _DrawsFromInput(TorchFunctionMode):
    """Serves each ``torch.rand(B, *shape)`` call from the next ``prod(shape)`` columns of ``noise`` ``[B, K]``;
    with ``noise=None`` it draws for real and records the widths (to size ``noise``). Any other sampling call is
    an error naming it."""

    def __init__(self, noise: torch.Tensor | None):
        super().__init__()
        self.noise, self.used, self.widths = noise, 0, []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func not in RANDOM_FUNCTIONS:
            return func(*args, **kwargs)
        if func is not torch.rand:
            raise RuntimeError(f"a deployed policy may sample only with torch.rand (served from its noise input), "
                               f"but it called {getattr(func, '__name__', func)}")
        dims = args[0] if len(args) == 1 and not isinstance(args[0], int) else args
        shape = torch.Size(kwargs.get("size", dims))
        width = math.prod(shape[1:])
        if self.noise is None:
            self.widths.append(width)
            return func(*args, **kwargs)
        if self.used + width > self.noise.shape[-1]:
            raise RuntimeError(f"the policy drew more uniforms than its noise input holds ({self.noise.shape[-1]})")
        draw = self.noise[:, self.used:self.used + width].reshape(shape)
        self.used += width
        return draw.to(kwargs.get("dtype") or draw.dtype)


class DeployablePolicy(nn.Module):
    """What both kinds share: the observation pipeline, the evaluation policy, the action box and the velocity
    scale. Build one with :func:`deployable_policy`."""

    def __init__(self, policy: TensorDictModuleBase, pipeline: ObservationPipeline, action_low: torch.Tensor,
                 action_high: torch.Tensor, velocity_scale: torch.Tensor, state_layout: dict[str, int],
                 observation_key: str = "observation"):
        super().__init__()
        self.policy = copy.deepcopy(policy).eval()
        self.pipeline = copy.deepcopy(pipeline).cpu()
        self.register_buffer("action_low", action_low.detach().float().cpu().clone())
        self.register_buffer("action_high", action_high.detach().float().cpu().clone())
        self.register_buffer("velocity_scale", velocity_scale.detach().float().cpu().clone())
        self.state_layout = dict(state_layout)
        self.observation_key = observation_key
        self.beams = None  # set by deployable_policy (the width of ``ranges``)
        self.noise_width = 0

    @property
    def state_size(self) -> int:
        return sum(self.state_layout.values())

    def _act(self, ranges, goal, prev_action, is_init, state, noise):
        observation = self.pipeline(ranges, goal, prev_action)
        batch = observation.shape[:1]
        entries: dict[str, Any] = {self.observation_key: observation, "is_init": is_init}
        start = 0
        for key, width in self.state_layout.items():
            entries[key] = state[:, start:start + width]
            start += width
        # Once the dry run of deployable_policy has shown that the policy draws nothing, the eager module skips the
        # mode: it costs a Python call per torch op.
        draws = _DrawsFromInput(noise) if noise is None or noise.shape[-1] else contextlib.nullcontext()
        with set_exploration_type(ExplorationType.DETERMINISTIC), draws:
            out = self.policy(TensorDict(entries, batch_size=batch))
        action = torch.minimum(torch.maximum(out["action"], self.action_low), self.action_high)
        next_state = [out["next", key] for key in self.state_layout]
        return action, action * self.velocity_scale, next_state, draws

    def example_inputs(self, batch: int = 1) -> tuple[torch.Tensor, ...]:
        """Inputs of :meth:`forward` for ``batch`` robots at an episode's start (zeros, full scan)."""
        raise NotImplementedError

    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()


class StatelessPolicy(DeployablePolicy):
    """``(ranges, goal, prev_action) -> (action, velocity)``."""

    input_names = ("ranges", "goal", "prev_action")
    output_names = ("action", "velocity")

    def forward(self, ranges: torch.Tensor, goal: torch.Tensor, prev_action: torch.Tensor):
        is_init = torch.zeros(ranges.shape[0], 1, dtype=torch.bool)
        action, velocity, _, _ = self._act(ranges, goal, prev_action, is_init, ranges[:, :0], ranges[:, :0])
        return action, velocity

    def example_inputs(self, batch: int = 1) -> tuple[torch.Tensor, ...]:
        return (torch.full((batch, self.beams), self.pipeline.range_max), torch.ones(batch, 2),
                torch.zeros(batch, 2))


class RecurrentPolicy(DeployablePolicy):
    """``(ranges, goal, prev_action, is_init, state, noise) -> (action, velocity, next_state)``; the initial state
    is zeros (what the algorithm's primer gives the collector)."""

    input_names = ("ranges", "goal", "prev_action", "is_init", "state", "noise")
    output_names = ("action", "velocity", "next_state")

    def forward(self, ranges: torch.Tensor, goal: torch.Tensor, prev_action: torch.Tensor, is_init: torch.Tensor,
                state: torch.Tensor, noise: torch.Tensor):
        action, velocity, next_state, _ = self._act(ranges, goal, prev_action, is_init, state, noise)
        return action, velocity, torch.cat(next_state, -1)

    def initial_state(self, batch: int = 1) -> torch.Tensor:
        return torch.zeros(batch, self.state_size)

    def example_inputs(self, batch: int = 1) -> tuple[torch.Tensor, ...]:
        return (torch.full((batch, self.beams), self.pipeline.range_max), torch.ones(batch, 2),
                torch.zeros(batch, 2), torch.ones(batch, 1, dtype=torch.bool), self.initial_state(batch),
                torch.full((batch, self.noise_width), 0.5))


def _state_layout(env: TransformedEnv) -> dict[str, int]:
    """``{key: width}`` of every entry the env's primers add (the recurrent state a collector carries)."""
    layout: dict[str, int] = {}
    for transform in env.transform:
        if isinstance(transform, TensorDictPrimer):
            for key, spec in transform.primers.items(True, True):
                if not isinstance(key, str) or len(spec.shape) != 1:
                    raise ValueError(f"primer {key!r} of shape {tuple(spec.shape)}: a deployed policy carries flat "
                                     "[width] state entries only")
                layout[key] = int(spec.shape[-1])
    return layout


def deployable_policy(env: TransformedEnv, policy: TensorDictModuleBase) -> StatelessPolicy | RecurrentPolicy:
    """The deployable module of ``policy`` (an ``Algorithm.eval_policy``) on ``env`` (the env stack it was built for,
    e.g. ``restore_policy(...).env``): stateless when the env has no primer, recurrent otherwise."""
    base = env.base_env
    layout = _state_layout(env)
    has_init = any(isinstance(t, InitTracker) for t in env.transform)
    supplied = {"observation", *layout, *(("is_init",) if has_init else ())}
    unknown = [key for key in policy.in_keys if key not in supplied]
    if unknown:
        raise ValueError(f"the policy reads {unknown}, which a deployed policy cannot supply (it gives "
                         f"{sorted(supplied)})")
    cfg = base.config
    box = env.action_spec_unbatched.space
    kind = RecurrentPolicy if layout else StatelessPolicy
    module = kind(policy, base.observation, box.low, box.high,
                  torch.tensor([cfg.max_linear_velocity, cfg.max_angular_velocity]), layout)
    module.beams = int(cfg.beams)
    # a dry run at an episode's start sizes the noise input (the policy's torch.rand draws per step)
    ranges, goal, prev = module.example_inputs(1)[:3]
    with torch.no_grad():
        _, _, _, draws = module._act(ranges, goal, prev, torch.ones(1, 1, dtype=torch.bool),
                                     torch.zeros(1, module.state_size), None)
    module.noise_width = sum(draws.widths)
    if module.noise_width and not layout:
        raise ValueError("the policy samples with torch.rand but has no recurrent state; export needs a "
                         "recurrent policy to carry a noise input")
    return module
