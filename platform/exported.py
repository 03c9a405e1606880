"""Exported policy files: write them (TorchScript, ONNX, a JSON manifest), run them (:class:`ExportedPolicy`, through
ONNX Runtime or TorchScript), check them against the eager policy, and drive the simulator with them.

Files of one export, for ``out=<dir>/<name>``: ``<name>.onnx``, ``<name>.ts`` (``torch.jit.trace``) and
``<name>.json``, the manifest: inputs and outputs, the LIDAR beams and angles, the speeds, the normalisation, the
recurrent state's layout, the code commit and the source checkpoint's sha256. Everything a robot needs besides the
file and :func:`tb3nav.envs.laserscan.laserscan_to_ranges` is in the manifest.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import types
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import InitTracker, TransformedEnv

from tb3nav.envs.observation import goal_polar
from tb3nav.platform.deploy import DeployablePolicy, RecurrentPolicy
from tb3nav.platform.evaluation import EvaluationResult, evaluate_policy
from tb3nav.platform.loop import EVAL_SEED_OFFSET, finish_env_stack, make_env_stack, seed_everything

__all__ = ["MANIFEST_FORMAT", "FORMATS", "ExportedPolicy", "PolicyController", "RecordedSteps", "export_files",
           "manifest_of", "record_steps", "action_differences", "evaluate_exported", "robot_inputs"]

MANIFEST_FORMAT = "tb3nav-exported-policy-v1"
#: format name -> file suffix
FORMATS = {"onnx": ".onnx", "torchscript": ".ts"}


# ------------------------------------------------------------------------------------------------ writing
def manifest_of(module: DeployablePolicy, cfg: Mapping[str, Any], env: TransformedEnv,
                metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest of ``module`` exported from a run with resolved config ``cfg``."""
    base = env.base_env
    recurrent = isinstance(module, RecurrentPolicy)
    shapes = dict(zip(module.input_names, (list(t.shape[1:]) for t in module.example_inputs(1))))
    pipeline = module.pipeline
    return {
        "format": MANIFEST_FORMAT,
        "algo": cfg["algo"]["name"],
        "inputs": [{"name": name, "shape": ["batch", *shapes[name]],
                    "dtype": "bool" if name == "is_init" else "float32"} for name in module.input_names],
        "outputs": list(module.output_names),
        "lidar": {"beams": module.beams, "beam_layout": base.config.beam_layout,
                  "angles_rad": base.beam_angles.tolist(), "angle_convention": "counter-clockwise from the heading",
                  "range_min": pipeline.range_min, "range_max": pipeline.range_max},
        "goal": {"distance": "metres from base_footprint", "angle": "radians, counter-clockwise, in [-pi, pi)"},
        "action": {"low": module.action_low.tolist(), "high": module.action_high.tolist()},
        "speeds": {"max_linear_velocity": float(module.velocity_scale[0]),
                   "max_angular_velocity": float(module.velocity_scale[1]),
                   "control_period_s": float(base.task.control_period)},
        "normalization": {"mode": base.config.normalization, "range_max": pipeline.range_max,
                          "goal_distance_scale": 1.0 / float(pipeline.goal_scale[0]),
                          "angle_scale": math.pi, "stage": base.config.stage},
        "recurrent": None if not recurrent else {
            "state_size": module.state_size, "initial_state": "zeros",
            "state_layout": _layout_slices(module.state_layout),
            "noise_size": module.noise_width, "noise": "uniform [0, 1) draws, new ones at every call",
        },
        "code": metadata.get("code"),
        "source": metadata.get("source"),
        "config": cfg,
    }


def _layout_slices(layout: Mapping[str, int]) -> dict[str, list[int]]:
    out, start = {}, 0
    for key, width in layout.items():
        out[key] = [start, start + width]
        start += width
    return out


def export_files(module: DeployablePolicy, out: str | Path, formats: tuple[str, ...],
                 manifest: Mapping[str, Any]) -> dict[str, Path]:
    """Write ``module`` as ``<out>.onnx`` and/or ``<out>.ts`` and the manifest ``<out>.json``; returns
    ``{format: path, "manifest": path}``. Every file goes through a temporary name, so a failed export leaves no
    partial file under the final name."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = module.example_inputs(2)
    written: dict[str, Path] = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer and exporter chatter about TensorDict's Python-side bookkeeping
        # One graph for both formats: torch.export inlines the Python-side pieces (TorchRL's SafeTanh is an
        # autograd.Function, which torch.jit.trace cannot save), and TorchScript traces that graph.
        batch = torch.export.Dim("batch")
        program = torch.export.export(module, example, dynamic_shapes=tuple({0: batch} for _ in example),
                                      strict=False)
        for name in formats:
            path = out.with_suffix(FORMATS[name])
            tmp = path.with_name(path.name + ".tmp")
            try:
                if name == "torchscript":  # traced for one robot: the trace fixes the batch size
                    traced = torch.jit.trace(program.module(), module.example_inputs(1), check_trace=False)
                    torch.jit.save(traced, str(tmp))
                else:
                    with _quiet():
                        torch.onnx.export(program, example, str(tmp), dynamo=True, external_data=False, verbose=False,
                                          input_names=list(module.input_names),
                                          output_names=list(module.output_names))
                tmp.replace(path)
            finally:
                tmp.unlink(missing_ok=True)
            written[name] = path
    path = out.with_suffix(".json")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**manifest, "files": {k: p.name for k, p in written.items()}}, indent=1))
    tmp.replace(path)
    written["manifest"] = path
    return written


@contextlib.contextmanager
def _quiet():
    """The ONNX exporter prints its progress and its graph optimiser logs every rewrite; a recipe's output is its
    JSON summary, so both are held back (errors still raise)."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


# ------------------------------------------------------------------------------------------------ running
class ExportedPolicy:
    """An exported file (``.onnx`` through ONNX Runtime on one thread, any batch size; or ``.ts`` through
    TorchScript, traced for one robot, so a batch runs row by row) and its manifest. Call it with the inputs of
    :mod:`tb3nav.platform.deploy` as numpy arrays or tensors (by name); returns ``{output name: numpy array}``."""

    def __init__(self, path: str | Path, threads: int = 1):
        self.path = Path(path)
        manifest_path = self.path.with_suffix(".json")
        if not self.path.is_file():
            raise FileNotFoundError(f"policy {str(self.path)!r} does not exist")
        if not manifest_path.is_file():
            raise FileNotFoundError(f"policy {str(self.path)!r}: its manifest {manifest_path.name} is missing")
        self.manifest = json.loads(manifest_path.read_text())
        self.input_names = [spec["name"] for spec in self.manifest["inputs"]]
        self.output_names = list(self.manifest["outputs"])
        if self.path.suffix == FORMATS["onnx"]:
            import onnxruntime

            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = threads
            self._session = onnxruntime.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
            self._module = None
        elif self.path.suffix == FORMATS["torchscript"]:
            self._session, self._module = None, torch.jit.load(str(self.path))
        else:
            raise ValueError(f"policy {str(self.path)!r}: the suffix must be one of {sorted(FORMATS.values())}")

    @property
    def recurrent(self) -> dict[str, Any] | None:
        return self.manifest["recurrent"]

    def initial_state(self, batch: int = 1) -> np.ndarray:
        return np.zeros((batch, self.recurrent["state_size"]), dtype=np.float32)

    def __call__(self, **inputs) -> dict[str, np.ndarray]:
        missing = [name for name in self.input_names if name not in inputs]
        if missing:
            raise ValueError(f"policy {self.path.name}: missing inputs {missing}; it takes {self.input_names}")
        arrays = [np.ascontiguousarray(_numpy(inputs[name], spec["dtype"]))
                  for name, spec in zip(self.input_names, self.manifest["inputs"])]
        if self._session is not None:
            outputs = self._session.run(self.output_names, dict(zip(self.input_names, arrays)))
        else:
            with torch.no_grad():
                rows = [self._module(*(torch.from_numpy(a[i:i + 1]) for a in arrays)) for i in range(len(arrays[0]))]
            outputs = [torch.cat(column).numpy() for column in zip(*rows)]
        return dict(zip(self.output_names, outputs))


def _numpy(value, dtype: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.bool_ if dtype == "bool" else np.float32)


# ------------------------------------------------------------------------------------------------ checking
def robot_inputs(env: TransformedEnv, prev_action: torch.Tensor) -> dict[str, torch.Tensor]:
    """What a robot's sensors give for every robot of ``env`` now: the observed (noisy) ranges in metres and the
    goal's distance and angle from the pose, plus ``prev_action`` (which the robot's own controller remembers)."""
    base = env.base_env
    return {"ranges": base.observed_ranges().float(), "goal": goal_polar(base.poses(), base.goals).float(),
            "prev_action": prev_action.float()}


@dataclass
class RecordedSteps:
    """Inputs of the deployed policy at ``count`` env steps driven by the eager policy, and the eager outputs."""

    inputs: dict[str, torch.Tensor]
    action: torch.Tensor
    next_state: torch.Tensor | None


@torch.no_grad()
def record_steps(env: TransformedEnv, policy: TensorDictModuleBase, module: DeployablePolicy, count: int,
                 seed: int = 0) -> RecordedSteps:
    """Drive ``env`` with the eager ``policy`` (deterministic) until ``count`` robot-steps are recorded; each step's
    random draws are replayed from a per-step seed, so the recorded ``noise`` is what the eager policy drew."""
    num_robots = env.batch_size[0]
    td = env.reset()
    prev = torch.zeros(num_robots, 2)
    rows: dict[str, list[torch.Tensor]] = {name: [] for name in module.input_names}
    actions, states = [], []
    recurrent = isinstance(module, RecurrentPolicy)
    for step in range(math.ceil(count / num_robots)):
        if recurrent:
            is_init = td["is_init"].reshape(num_robots, 1)
            state = torch.cat([td[key] for key in module.state_layout], -1)
        inputs = robot_inputs(env, prev)
        torch.manual_seed(seed + step)
        td = policy(td)
        if recurrent:
            torch.manual_seed(seed + step)
            inputs.update(is_init=is_init, state=state, noise=torch.rand(num_robots, module.noise_width))
            states.append(torch.cat([td["next", key] for key in module.state_layout], -1))
        for name in module.input_names:
            rows[name].append(inputs[name])
        actions.append(td["action"].clone())
        td, td_next = env.step_and_maybe_reset(td)
        done = td["next", "done"].reshape(num_robots, 1)  # those robots were reset: a new episode, no action yet
        prev = torch.where(done, 0.0, td["action"].clamp(module.action_low, module.action_high))
        td = td_next
    cut = slice(0, count)
    return RecordedSteps({k: torch.cat(v)[cut] for k, v in rows.items()}, torch.cat(actions)[cut],
                         torch.cat(states)[cut] if states else None)


def action_differences(recorded: RecordedSteps, runner) -> dict[str, float]:
    """Largest absolute differences between ``runner`` (a :class:`DeployablePolicy` or an
    :class:`ExportedPolicy`) on the recorded inputs and the eager policy's outputs."""
    if isinstance(runner, DeployablePolicy):
        with torch.no_grad():
            outputs = dict(zip(runner.output_names, (t.numpy() for t in runner(*recorded.inputs.values()))))
    else:
        outputs = runner(**recorded.inputs)
    out = {"action": float(np.abs(outputs["action"] - recorded.action.numpy()).max())}
    if recorded.next_state is not None:
        out["next_state"] = float(np.abs(outputs["next_state"] - recorded.next_state.numpy()).max())
    return out


# ------------------------------------------------------------------------------------------------ closed loop
class PolicyController:
    """What a robot runs at every control step (the ROS 2 node of docs/deploy.md, and every robot of
    :func:`evaluate_exported`): an :class:`ExportedPolicy` plus what it must remember between steps, the previous
    action, the latent state and whether an episode just started. The policy's uniforms (recurrent policies) come
    from torch's global generator, the stream the eager policy draws from.

    Example::

        controller = PolicyController("policy.onnx")
        linear, angular = controller.step(ranges, goal)[0]  # ranges [1, beams] m, goal [1, 2] (m, rad)
        controller.reset()                                  # a new goal: a new episode
    """

    def __init__(self, path: str | Path, robots: int = 1):
        self.policy = ExportedPolicy(path)
        self.prev_action = torch.zeros(robots, 2)
        self.first = torch.ones(robots, 1, dtype=torch.bool)
        self.state = self.policy.initial_state(robots) if self.policy.recurrent else None

    def reset(self, robots: torch.Tensor | None = None) -> None:
        """Start a new episode for ``robots`` (an ``[R]`` or ``[R, 1]`` bool mask; all of them by default)."""
        mask = torch.ones_like(self.first) if robots is None else robots.reshape(self.first.shape).bool()
        self.prev_action = torch.where(mask, 0.0, self.prev_action)
        self.first = self.first | mask

    def step(self, ranges, goal) -> np.ndarray:
        """``[R, 2]`` linear (m/s) and angular (rad/s) velocities from ``ranges`` ``[R, beams]`` (m) and ``goal``
        ``[R, 2]`` (distance in m, angle in rad); the action itself is in :attr:`prev_action` afterwards."""
        inputs = {"ranges": ranges, "goal": goal, "prev_action": self.prev_action}
        if self.state is not None:
            noise = torch.rand(self.first.shape[0], self.policy.recurrent["noise_size"])
            inputs.update(is_init=self.first, state=self.state, noise=noise)
        outputs = self.policy(**inputs)
        if self.state is not None:
            self.state = outputs["next_state"]
        self.prev_action = torch.from_numpy(outputs["action"])
        self.first = torch.zeros_like(self.first)
        return outputs["velocity"]


class _ExportedRobots(TensorDictModuleBase):
    """Every robot of ``env`` driven by a :class:`PolicyController` from its own sensor readings
    (:func:`robot_inputs`); an episode starts where the env's ``is_init`` says so."""

    def __init__(self, env: TransformedEnv, path: str | Path):
        super().__init__()
        self.env, self.controller = env, PolicyController(path, robots=env.batch_size[0])
        self.in_keys, self.out_keys = ["is_init"], ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        controller = self.controller
        controller.reset(td["is_init"])
        sensed = robot_inputs(self.env, controller.prev_action)
        controller.step(sensed["ranges"], sensed["goal"])
        td.set("action", controller.prev_action.clone())
        return td


def evaluate_exported(path: str | Path, *, episodes: int = 100, num_robots: int | None = None,
                      seed: int | None = None, env_overrides: Mapping[str, Any] | None = None) -> EvaluationResult:
    """Evaluate an exported file in the simulator of its manifest's env on ``episodes`` episodes.

    ``seed`` (default: the training seed + ``EVAL_SEED_OFFSET``, as ``tb3nav-evaluate``) seeds the env and torch's
    global generator right before the first reset; an eager policy evaluated after the same ``seed_everything``
    drives the very same episodes."""
    cfg = OmegaConf.create(ExportedPolicy(path).manifest["config"])
    if env_overrides:
        cfg.env = OmegaConf.merge(cfg.env, dict(env_overrides))
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    env = make_env_stack(cfg.env, seed=seed, num_robots=num_robots)
    finish_env_stack(env, types.SimpleNamespace(env_transforms=lambda: [InitTracker()]))
    try:
        seed_everything(seed)
        return evaluate_policy(env, _ExportedRobots(env, path), episodes, seed=seed)
    finally:
        env.close()
