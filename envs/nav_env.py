"""The batched TurtleBot3 navigation environment as a TorchRL :class:`~torchrl.envs.EnvBase`.

One env object steps N robots (``batch_size=[N]``), each in its own copy of a stage, through a simulator backend
(:mod:`tb3nav.envs.pybullet_sim` by default, :mod:`tb3nav.envs.tensor_sim` as the fast analytic one). This module
owns everything the backends share, so that they agree exactly: goals, reward, termination, LIDAR noise, beam
selection, observation normalisation, per-robot resets and seeding.

The task (the study's ``turtle_env/turtle.py``; constants in ``assets/stages.json``):
- action ``[v, w]`` normalised to ``[0, 1] x [-1, 1]``, scaled by ``max_linear_velocity`` / ``max_angular_velocity``;
  one step is 0.15 s of simulated time;
- +100 and *terminated* when the robot is within 0.4 m of the goal; -10 and *terminated* on a collision;
  -10 and *truncated* at the step limit (``timeout="terminate"`` gives the study's timeout-as-terminal); checks in
  that order (goal, collision, timeout).

Example::

    >>> from tb3nav.envs.nav_env import TurtleBot3NavEnv
    >>> env = TurtleBot3NavEnv(stage="1", num_robots=4, beams=10, seed=0)
    >>> td = env.rollout(10, break_when_any_done=False)
    >>> td["next", "observation"].shape
    torch.Size([4, 10, 14])
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tb3nav.envs.observation import NORMALIZATIONS, ObservationPipeline, goal_polar
from tb3nav.envs.simulator import NavSimulator, beam_angles
from tb3nav.envs.stages import Stage, known_stages, load_stage, robot_facts, sample_goals, task_facts
from tb3nav.envs.tensor_sim import TensorSimulator

__all__ = ["NavEnvConfig", "TurtleBot3NavEnv", "make_env", "make_simulator", "OBSERVATION_KEYS", "INFO_KEYS"]

#: Keys of each observation, in the order they are concatenated into ``observation``.
OBSERVATION_KEYS = ("lidar", "goal", "prev_action")
#: Per-step outcome flags (``[N, 1]`` bool), written next to the observation.
INFO_KEYS = ("success", "collision", "timeout")
#: Every ``[N, 1]`` bool flag of a step's output, in the column order of the env's outcome table.
OUTCOME_COLUMNS = (*INFO_KEYS, "terminated", "truncated", "done")
#: Config fields that do not change what the env computes, so a checkpoint loads across them.
_STATE_FREE_FIELDS = ("device", "real_time", "ray_threads")
#: The env's own tensors in a checkpoint (besides the config, the generator, the started flag and the simulator's).
_STATE_TENSORS = {"goals": "_goals", "steps": "_steps", "prev_action": "_prev_action", "ranges": "_ranges"}

_CHOICES: dict[str, tuple] = {
    "beams": (10, 360),
    "beam_layout": ("uniform", "paper"),
    "backend": ("pybullet", "tensor"),
    "motion": ("kinematic", "dynamic"),
    "normalization": NORMALIZATIONS,
    "collision_check": ("clearance", "paper"),
    "timeout": ("truncate", "terminate"),
}


#: The action's box (low, high): linear in [0, 1], angular in [-1, 1], as the study's policy outputs it.
_ACTION_BOX = ([0.0, -1.0], [1.0, 1.0])
#: Each observation part's box. Both normalisations map into them: ``scaled`` by construction, ``tanh`` because
#: every raw value is non-negative (ranges, distance, linear action) or signed (angle, angular action).
_PART_BOXES = {"lidar": (0.0, 1.0), "goal": _ACTION_BOX, "prev_action": _ACTION_BOX}


def _bounded(low, high, n: int, width: int, device: torch.device) -> Bounded:
    """An ``[n, width]`` float32 box from scalar or per-column bounds."""
    lo = torch.as_tensor(low, dtype=torch.float32, device=device).expand(width).clone()
    hi = torch.as_tensor(high, dtype=torch.float32, device=device).expand(width).clone()
    return Bounded(lo.expand(n, width), hi.expand(n, width), (n, width), dtype=torch.float32, device=device)


@dataclass
class NavEnvConfig:
    """Every option of the navigation env (also the Hydra schema of the ``env`` config group).

    Attributes:
        stage: ``"1"`` … ``"6"`` (see :func:`tb3nav.envs.stages.known_stages`).
        num_robots: N robots stepped together, each in its own copy of the stage.
        beams: LIDAR beams observed: 10 or 360.
        beam_layout: for 10 beams, ``uniform`` (36 degrees apart, as the study describes) or ``paper`` (the study
            code's indices 0, 39, …, 351).
        backend: ``pybullet`` (reference) or ``tensor`` (analytic, batched torch; stage 6's free walls are static).
        motion: ``kinematic`` (exact unicycle) or ``dynamic`` (PyBullet wheel motors, ``physics_dt`` sub-steps).
        physics_dt: physics sub-step of the dynamic mode; 1/60 s tracks the unicycle as well as 1/240 s.
        lidar_noise: add Gaussian range noise (Gazebo's LDS-01 model: σ = 0.01 m) to the observed beams.
        lidar_noise_std: σ of that noise, in metres.
        max_linear_velocity: m/s at action[0] = 1 (Burger: 0.22; the study's code: 0.1).
        max_angular_velocity: rad/s at action[1] = ±1 (Burger: 2.84; the study's code: 0.2).
        normalization: ``scaled`` (ranges / 3.5 m, distance / stage diagonal, angle / π) or ``tanh`` (the study's:
            tanh of the raw values).
        collision_check: ``clearance``: anything within 0.2 m of the LIDAR origin in the scan plane (what a full
            360-beam scan under 0.2 m detects, without its blind spot inside 0.12 m); ``paper``: the study's rule,
            the minimum of the *observed* (noisy) beams under 0.2 m, plus body contact (a robot would otherwise
            drive through a wall between two of 10 beams).
        max_steps: step limit; ``None`` takes the stage's (300, the study's test-time limit).
        timeout: ``truncate`` (default: a timeout is not a terminal state) or ``terminate`` (the study's).
        real_time: pace each step to 0.15 s of wall clock (6.67 Hz), as the study's Gazebo loop ran.
        ray_threads: ``numThreads`` of PyBullet's ``rayTestBatch`` (0: all cores).
        device: torch device of the env's tensors (``tensor`` backend: where it computes).
    """

    stage: str = "1"
    num_robots: int = 8
    beams: int = 10
    beam_layout: str = "uniform"
    backend: str = "pybullet"
    motion: str = "kinematic"
    physics_dt: float = 1.0 / 60.0
    lidar_noise: bool = True
    lidar_noise_std: float = 0.01
    max_linear_velocity: float = 0.22
    max_angular_velocity: float = 2.84
    normalization: str = "scaled"
    collision_check: str = "clearance"
    max_steps: int | None = None
    timeout: str = "truncate"
    real_time: bool = False
    ray_threads: int = 0
    device: str = "cpu"

    def validate(self) -> "NavEnvConfig":
        """Raise ``ValueError`` naming the field and its allowed values for any bad option."""
        for name, allowed in _CHOICES.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"env.{name}: {value!r} is not one of {', '.join(map(repr, allowed))}")
        try:
            load_stage(self.stage)
        except ValueError:
            raise ValueError(
                f"env.stage: unknown stage {self.stage!r}; known stages are {', '.join(known_stages())}"
            ) from None
        if int(self.num_robots) != self.num_robots or self.num_robots < 1:
            raise ValueError(f"env.num_robots: must be a positive integer, got {self.num_robots!r}")
        if self.max_steps is not None and (int(self.max_steps) != self.max_steps or self.max_steps < 1):
            raise ValueError(f"env.max_steps: must be a positive integer or null, got {self.max_steps!r}")
        for name in ("physics_dt", "max_linear_velocity", "max_angular_velocity"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"env.{name}: must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.lidar_noise_std) and self.lidar_noise_std >= 0):
            raise ValueError(f"env.lidar_noise_std: must be >= 0, got {self.lidar_noise_std!r}")
        if self.ray_threads < 0:
            raise ValueError(f"env.ray_threads: must be >= 0, got {self.ray_threads!r}")
        return self


def make_simulator(config: NavEnvConfig, stage: Stage, angles: torch.Tensor) -> NavSimulator:
    """Build the backend ``config.backend`` for ``stage`` casting ``angles``."""
    if config.backend == "pybullet":
        from tb3nav.envs.pybullet_sim import PyBulletSimulator

        return PyBulletSimulator(stage, config.num_robots, angles, motion=config.motion, physics_dt=config.physics_dt,
                                 ray_threads=config.ray_threads)
    if config.backend == "tensor":
        if config.motion != "kinematic":
            raise ValueError("env.motion: the tensor backend supports only 'kinematic'")
        return TensorSimulator(stage, config.num_robots, angles, device=config.device)
    raise ValueError(f"env.backend: {config.backend!r} is not one of 'pybullet', 'tensor'")


def _coerce(config: NavEnvConfig | dict | Any | None, overrides: dict) -> NavEnvConfig:
    """Accept a NavEnvConfig, a mapping or an OmegaConf node, plus keyword overrides."""
    if config is None:
        base = NavEnvConfig()
    elif isinstance(config, NavEnvConfig):
        base = config
    else:
        mapping = dict(config.items()) if hasattr(config, "items") else dict(config)
        known = {f.name for f in fields(NavEnvConfig)}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise ValueError(f"env: unknown option(s) {unknown}; known options are {sorted(known)}")
        base = NavEnvConfig(**mapping)
    unknown = sorted(set(overrides) - {f.name for f in fields(NavEnvConfig)})
    if unknown:
        raise ValueError(f"env: unknown option(s) {unknown}; known options are {[f.name for f in fields(NavEnvConfig)]}")
    cfg = replace(base, **overrides)
    cfg.stage = str(cfg.stage).lower().removeprefix("stage")
    return cfg.validate()


class TurtleBot3NavEnv(EnvBase):
    """N TurtleBot3 Burgers navigating to goals in one stage, from LIDAR, goal distance/angle and previous action.

    Args:
        config: a :class:`NavEnvConfig` (or a mapping of its fields); keyword ``overrides`` replace fields.
        seed: seeds goals and noise (the physics is deterministic); ``None`` draws one from torch's global RNG.

    Keys (``N = num_robots``, ``B = beams``):
        - ``action`` ``[N, 2]``: (linear, angular) in ``[0, 1] x [-1, 1]``; out-of-range values are clipped, NaN or a
          wrong shape raise ``ValueError``.
        - ``observation`` ``[N, B + 4]``: the concatenation of ``lidar`` ``[N, B]``, ``goal`` ``[N, 2]`` (distance,
          angle to the goal in the robot frame, wrapped to ±π before scaling) and ``prev_action`` ``[N, 2]``.
        - ``reward`` ``[N, 1]``, ``done`` / ``terminated`` / ``truncated`` ``[N, 1]`` bool.
        - ``success`` / ``collision`` / ``timeout`` ``[N, 1]`` bool: how this step ended an episode, if it did.

    Resets: ``reset()`` or a ``_reset`` mask ``[N, 1]`` returns the masked robots to the stage's start pose with a
    new goal (stage 6's movable walls of their copies are restored too); the others are untouched. The env does not
    reset itself: TorchRL's collectors and ``step_and_maybe_reset`` do.
    """

    batch_locked = True

    def __init__(self, config: NavEnvConfig | dict | None = None, *, seed: int | None = None, **overrides):
        cfg = _coerce(config, overrides)
        super().__init__(device=torch.device(cfg.device), batch_size=torch.Size([cfg.num_robots]))
        self.config = cfg
        self.stage = load_stage(cfg.stage)
        self.robot = robot_facts()
        self.task = task_facts()
        self.max_steps = int(cfg.max_steps or self.stage.max_steps)
        n = cfg.num_robots
        angles, self.beam_indices = beam_angles(cfg.beams, cfg.beam_layout)
        self.beam_angles = angles.to(self.device)
        self.sim = make_simulator(cfg, self.stage, angles)
        self._rng = torch.Generator(device=self.device)
        self._make_specs()

        self.observation = ObservationPipeline.for_stage(self.stage, cfg.normalization).to(self.device)
        self._init_state()
        self._init_tables()
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)).item())
        self.set_seed(seed)

    def _init_state(self) -> None:
        """The env's state beside the simulator's: goals, step counters, the last action and observed ranges."""
        n, dev = self.config.num_robots, self.device
        self._goals = torch.zeros(n, 2, dtype=torch.float64, device=dev)
        self._steps = torch.zeros(n, dtype=torch.long, device=dev)
        self._prev_action = torch.zeros(n, 2, dtype=torch.float32, device=dev)
        self._ranges = torch.zeros(n, self.config.beams, dtype=torch.float32, device=dev)
        self._started = False  # the first reset covers every robot, whatever its mask
        self._next_wall_time = 0.0
        # Every episode starts at the stage's start pose in a restored world, so the noise-free scan there is the
        # same for every robot and every episode: cast it once instead of re-scanning on each partial reset.
        self._start_pose = torch.tensor(self.stage.start_pose, dtype=torch.float64, device=dev)
        self.sim.set_poses(torch.arange(n, device=dev), self._start_pose.expand(n, 3).clone())
        self._start_ranges = self.sim.scan()[0].to(device=dev, dtype=torch.float32)

    def _init_tables(self) -> None:
        """Constant tensors of a step: velocity scale, action box, and the outcome tables (see :meth:`_step`)."""
        cfg, task, dev = self.config, self.task, self.device
        self._velocity_scale = torch.tensor(
            [cfg.max_linear_velocity, cfg.max_angular_velocity], dtype=torch.float64, device=dev
        )
        self._action_low, self._action_high = (torch.tensor(bound, device=dev) for bound in _ACTION_BOX)
        # Rows: outcome 0 running, 1 success, 2 collision, 3 timeout; columns: OUTCOME_COLUMNS.
        timeout_ends = "terminated" if cfg.timeout == "terminate" else "truncated"
        ends = ((), ("success", "terminated", "done"), ("collision", "terminated", "done"),
                ("timeout", timeout_ends, "done"))
        self._outcome_flags = torch.tensor([[key in e for key in OUTCOME_COLUMNS] for e in ends], device=dev)
        self._outcome_rewards = torch.tensor(
            [[0.0], [task.reward_goal], [task.reward_collision], [task.reward_timeout]], device=dev
        )

    # ----------------------------------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        n, b, dev = self.config.num_robots, self.config.beams, self.device
        widths = {"lidar": b, "goal": 2, "prev_action": 2}
        parts = {key: _bounded(*_PART_BOXES[key], n, width, dev) for key, width in widths.items()}
        observation = Bounded(torch.cat([spec.space.low for spec in parts.values()], -1),
                              torch.cat([spec.space.high for spec in parts.values()], -1),
                              (n, b + 4), dtype=torch.float32, device=dev)
        flags = {key: Categorical(2, (n, 1), dtype=torch.bool, device=dev) for key in OUTCOME_COLUMNS}
        self.observation_spec = Composite(observation=observation, **parts, **{key: flags[key] for key in INFO_KEYS},
                                          shape=self.batch_size, device=dev)
        self.action_spec = _bounded(*_ACTION_BOX, n, 2, dev)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32, device=dev)
        self.full_done_spec = Composite(**{key: flags[key] for key in ("done", "terminated", "truncated")},
                                        shape=self.batch_size, device=dev)

    # ----------------------------------------------------------------------------------------------- seeding
    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(int(seed) if seed is not None else 0)

    # ----------------------------------------------------------------------------------------------- helpers
    def _observe_lidar(self, clean: torch.Tensor) -> torch.Tensor:
        """Noisy observed ranges from noise-free ones: Gaussian noise on hits only (a miss reads range_max, as the
        study replaced Gazebo's inf by 3.5), then clipped to the sensor's range."""
        cfg = self.config
        ranges = clean.to(device=self.device, dtype=torch.float32)
        if cfg.lidar_noise and cfg.lidar_noise_std > 0:
            noise = torch.randn(tuple(ranges.shape), generator=self._rng, device=self.device)
            ranges = ranges + noise.mul_(cfg.lidar_noise_std).masked_fill_(ranges >= self.robot.lidar_range_max, 0.0)
        return self.observation.clip_ranges(ranges)

    def _pack(self, parts: tuple[torch.Tensor, ...], flags: torch.Tensor, reward: torch.Tensor | None = None):
        """The output tensordict; ``parts`` are the normalised (lidar, goal, prev_action) and ``flags`` is
        ``[N, len(OUTCOME_COLUMNS)]`` bool, each column one ``[N, 1]`` entry."""
        lidar, goal, prev = parts
        entries = {"observation": torch.cat(parts, -1), "lidar": lidar, "goal": goal, "prev_action": prev,
                   **{key: flags[:, i : i + 1] for i, key in enumerate(OUTCOME_COLUMNS)}}
        if reward is not None:
            entries["reward"] = reward
        return TensorDict(entries, batch_size=self.batch_size, device=self.device)

    def _validated_action(self, action: torch.Tensor | None) -> torch.Tensor:
        """The action clipped to its box, as a new float32 tensor on the env's device; ``ValueError`` for a missing,
        wrong-shaped or non-finite one."""
        n = self.config.num_robots
        if action is None:
            raise ValueError("action: missing from the input tensordict (expected key 'action' of shape [N, 2])")
        if tuple(action.shape) != (n, 2):
            raise ValueError(f"action: expected shape ({n}, 2) = (num_robots, [linear, angular]), got {tuple(action.shape)}")
        # Detached: a policy run outside no_grad must not drag autograd into the simulator.
        action = action.detach().to(device=self.device, dtype=torch.float32)
        # One reduction on the hot path: the sum is finite iff every entry is, barring an overflow of huge finite
        # values, which the exact per-robot check below then clears.
        if not math.isfinite(float(action.sum())):
            finite = torch.isfinite(action).all(-1)
            if not bool(finite.all()):
                bad = (~finite).nonzero().flatten().tolist()
                raise ValueError(f"action: NaN or infinite values for robots {bad}; actions must be finite")
        return torch.clamp(action, self._action_low, self._action_high)  # a new tensor

    # ----------------------------------------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.config.num_robots
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).to(self.device)
        if mask is None or not self._started:
            ids = torch.arange(n, device=self.device)
            self._started = True
        else:
            ids = mask.nonzero().flatten()
        k = ids.numel()
        flags = torch.zeros(n, len(OUTCOME_COLUMNS), dtype=torch.bool, device=self.device)  # nothing has ended
        if k:
            parts = self._reset_robots(ids)
        if k == n:
            return self._pack(parts, flags)
        # A partial reset: only the masked rows are ever read. EnvBase.reset merges this output into its input with
        # ``where(~_reset, ...)``, so every other row comes from the input tensordict; they are left at zero here
        # instead of being copied from the last step.
        full = [torch.zeros(n, width, device=self.device) for width in (self.config.beams, 2, 2)]
        if k:
            for whole, value in zip(full, parts):
                whole[ids] = value
        return self._pack(tuple(full), flags)

    def _reset_robots(self, ids: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Start a new episode for robots ``ids``: the start pose, a new goal, zeroed counters; returns their first
        normalised observation parts."""
        k = ids.numel()
        start = self._start_pose.expand(k, 3)
        self.sim.set_poses(ids, start.clone())
        self._goals[ids] = sample_goals(self.stage, k, self._rng, dtype=torch.float64)
        self._steps[ids] = 0
        self._prev_action[ids] = 0.0
        ranges = self._observe_lidar(self._start_ranges.expand(k, -1))
        self._ranges[ids] = ranges
        return self.observation.normalise(ranges, goal_polar(start, self._goals[ids]), self._prev_action[ids])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg, task = self.config, self.task
        action = self._validated_action(tensordict.get("action", None))
        velocity = action.to(torch.float64) * self._velocity_scale
        if cfg.real_time:
            self._pace()
        self.sim.advance(velocity[:, 0], velocity[:, 1], task.control_period)
        self._steps += 1
        self._prev_action.copy_(action)
        self._ranges.copy_(self._observe_lidar(self.sim.scan()))
        polar = goal_polar(self.sim.poses().to(self.device), self._goals)

        # Checks in the study's order: goal, then collision, then timeout (turtle_env/turtle.py): one outcome code
        # per robot, 0 running, 1 success, 2 collision, 3 timeout, and every flag and reward read from a table by it.
        success = polar[:, 0] < task.goal_radius
        if cfg.collision_check == "clearance":
            hit = self.sim.clearance().to(self.device) < task.collision_distance
        else:
            hit = (self._ranges.amin(-1) < task.collision_distance) | self.sim.in_contact().to(self.device)
        outcome = (self._steps >= self.max_steps).long().mul_(3).masked_fill_(hit, 2).masked_fill_(success, 1)
        parts = self.observation.normalise(self._ranges, polar, action)
        return self._pack(parts, self._outcome_flags[outcome], reward=self._outcome_rewards[outcome])

    def _pace(self) -> None:
        """Real-time mode: at most one step per control period of wall clock (the study's 6.67 Hz loop)."""
        now = time.perf_counter()
        if self._next_wall_time > now:
            time.sleep(self._next_wall_time - now)
            now = self._next_wall_time
        self._next_wall_time = now + self.task.control_period

    # ----------------------------------------------------------------------------------------------- extras
    @property
    def observation_slices(self) -> dict[str, slice]:
        """Where each of :data:`OBSERVATION_KEYS` lies in ``observation`` (widths from the specs), e.g. for a loss
        that weighs the goal apart from the scan (``algo.reco_part_weights``)."""
        slices, start = {}, 0
        for key in OBSERVATION_KEYS:
            width = self.observation_spec[key].shape[-1]
            slices[key] = slice(start, start + width)
            start += width
        return slices

    @property
    def goals(self) -> torch.Tensor:
        """``[N, 2]`` current goals in the stage frame (float64)."""
        return self._goals.clone()

    @property
    def step_counts(self) -> torch.Tensor:
        """``[N]`` steps taken in each robot's current episode."""
        return self._steps.clone()

    def poses(self) -> torch.Tensor:
        """``[N, 3]`` (x, y, yaw) of every robot in the stage frame (float64)."""
        return self.sim.poses().to(self.device).clone()

    def set_goals(self, ids: torch.Tensor, goals: torch.Tensor) -> None:
        """Place the goals of robots ``ids`` by hand (tests, scripted evaluation); the next step sees them."""
        self._goals[ids] = goals.to(self._goals)

    def observed_ranges(self) -> torch.Tensor:
        """``[N, B]`` the last observed (noisy, un-normalised) ranges in metres."""
        return self._ranges.clone()

    def render(self, robot: int = 0, size: int = 480) -> np.ndarray:
        """Top-down RGB image ``[size, size, 3]`` uint8 of robot ``robot``'s copy: walls, obstacles, the robot and its
        heading, its goal and its last LIDAR rays."""
        from tb3nav.envs.render import render_topdown

        pose = self.sim.poses()[robot].cpu().numpy()
        return render_topdown(
            self.stage,
            pose=pose,
            goal=self._goals[robot].cpu().numpy(),
            ranges=self._ranges[robot].cpu().numpy(),
            angles=self.beam_angles.cpu().numpy(),
            lidar_offset=self.robot.lidar_mount[0],
            range_max=self.robot.lidar_range_max,
            goal_radius=self.task.goal_radius,
            size=size,
        )

    # ----------------------------------------------------------------------------------------------- checkpoints
    def checkpoint_state(self) -> dict:
        """Everything the env's future depends on, for ``torch.save``: the config, goals, step counters, previous
        action, observed ranges, the started flag, the state of the generator every draw comes from (goals and
        LIDAR noise) and the simulator's state (:meth:`NavSimulator.checkpoint_state`: poses; for dynamic PyBullet
        the whole physics world, velocities, joint states, free walls and contact caches included).

        A fresh env of the same config that loads it with :meth:`load_checkpoint_state` continues bitwise like this
        one, given the same actions, on every backend and motion."""
        return {"config": asdict(self.config), "started": self._started, "rng": self._rng.get_state(),
                **{key: getattr(self, name).clone() for key, name in _STATE_TENSORS.items()},
                "simulator": self.sim.checkpoint_state()}

    def load_checkpoint_state(self, state: Mapping) -> None:
        """Restore a :meth:`checkpoint_state` of an env of the same config (all fields but
        ``device``, ``real_time`` and ``ray_threads``); ``ValueError`` naming the first field that differs."""
        missing = [key for key in ("config", "started", "rng", "simulator", *_STATE_TENSORS) if key not in state]
        if missing:
            raise ValueError(f"env checkpoint: missing {missing}; expected what TurtleBot3NavEnv.checkpoint_state() "
                             f"returns")
        saved, here = state["config"], asdict(self.config)
        for name, value in here.items():
            if name not in _STATE_FREE_FIELDS and saved.get(name) != value:
                raise ValueError(f"env.{name}: the checkpoint's env has {saved.get(name)!r}, this one {value!r}; "
                                 f"build the env with the checkpoint's config")
        for key, name in _STATE_TENSORS.items():
            getattr(self, name).copy_(state[key])
        self._started = bool(state["started"])
        self._rng.set_state(state["rng"])
        self.sim.load_checkpoint_state(state["simulator"])

    def close(self, *, raise_if_closed: bool = True) -> None:
        sim = getattr(self, "sim", None)
        if sim is not None:
            sim.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # pragma: no cover - older signature
            super().close()


def make_env(config: NavEnvConfig | dict | None = None, seed: int | None = None, **overrides) -> TurtleBot3NavEnv:
    """Build a :class:`TurtleBot3NavEnv` from a config (dataclass, mapping or OmegaConf node) and overrides."""
    return TurtleBot3NavEnv(config, seed=seed, **overrides)
