"""The one training loop of tb3nav: collect, store, update, log, evaluate, checkpoint. It never asks which
algorithm it runs; everything algorithm-specific comes through :class:`tb3nav.platform.algorithm.Algorithm`.

One iteration (:func:`_train_iteration`)::

    batch = collect_batch(env, policy, ...)  # [N, T] from the batched env (random actions during the prefill,
                                             #  then algo.collect_policy under ExplorationType.RANDOM)
    replay_buffer.extend(batch)              # the algorithm's buffer (flat, or sequences via SliceSampler)
    algo.on_collected(batch, env_steps)
    for _ in range(updates_due): algo.update(replay_buffer.sample())
    log / evaluate / checkpoint when their intervals are crossed

Update ratio: after the prefill, the total number of updates is always
``learn_start_updates + round((env_steps - learn_start_env_steps) * algo.updates_per_env_step)`` (an exact running
count, so the ratio holds for any number of robots and any batch size; no burst for the prefill itself).
``learn_start_env_steps`` is ``algo.prefill_steps`` for a fresh run.

Collection and learning alternate in one process, so the learner may use every core without fighting the simulator.
The loop steps the env itself rather than through TorchRL's ``Collector``: the tensordict carried from one batch to
the next (the next step's input: observation, recurrent state, ``is_init``, running episode return and length) must
go into the checkpoint, and the collector keeps it only in private attributes.

Exact resume: ``<run_dir>/last.pt`` (saved at batch boundaries only) holds the algorithm's state, the loop's counters
and logging window, the env's own state (``checkpoint_state()``, where the env has one) with the carried tensordict,
every global RNG state and, if ``train.checkpoint_replay_buffer``, the name of the replay-buffer file saved with it.
A run killed at any moment and started again with the same command loads it, drops the metric rows past its step
and continues as if it had never stopped. An env without ``checkpoint_state`` restarts its episodes from a reset.
Without a saved replay buffer the run first refills ``algo.prefill_steps`` env steps with its current policy, then
updates continue at the same ratio.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import secrets
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tb3nav.envs.render import save_gif
from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.checkpoint import (
    BUFFER_FORMAT,
    CHECKPOINT_FORMAT,
    CheckpointError,
    capture_rng,
    check_compatible,
    load_checkpoint,
    load_replay_buffer_state,
    replay_buffer_state,
    restore_rng,
)
from tb3nav.platform.cli import one_line
from tb3nav.platform.config import (
    ConfigError,
    as_schema,
    config_hash,
    require,
    resolve_callable,
    schema_defaults,
    validate_run,
)
from tb3nav.platform.evaluation import OUTCOMES, EvaluationResult, evaluate_policy
from tb3nav.platform.files import atomic_torch_save, atomic_write_text
from tb3nav.platform.metrics import MetricLogger, start_wandb
from tb3nav.platform.rundir import RunDirectory
from tb3nav.platform.provenance import continued_code_state, machine_state
from tb3nav.platform.warm_start import warm_start

__all__ = [
    "train",
    "restore_checkpoint",
    "RestoredRun",
    "build_run",
    "collect_batch",
    "make_env_stack",
    "finish_env_stack",
    "resolve_device",
    "seed_everything",
    "LoopState",
    "WindowStats",
    "EVAL_SEED_OFFSET",
]

log = logging.getLogger(__name__)

#: The evaluation env's seed is ``seed + EVAL_SEED_OFFSET``: its own goal stream, the same at every evaluation.
EVAL_SEED_OFFSET = 1_000_003


def _invocation() -> str:
    """The command that makes this run again, as a user would type it: under Hydra, ``tb3nav-train`` with this job's
    own overrides (a sweep's job is launched by joblib or submitit with their own command lines); otherwise the
    command line that started this process (``python -m <module> ...`` for a module run, the script's name)."""
    if HydraConfig.initialized():
        return shlex.join(["tb3nav-train", *HydraConfig.get().overrides.task])
    if not sys.argv:
        return ""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name:
        return shlex.join(["python", "-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]])
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def seed_everything(seed: int) -> None:
    """Seed torch, numpy's global RNG and python's ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else as given (``cuda`` without CUDA is an error)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    require(device.type != "cuda" or torch.cuda.is_available(), "train.device", name,
            "CUDA is not available here; use cpu or auto")
    return device


def make_env_stack(
    env_cfg: Mapping[str, Any] | DictConfig,
    *,
    seed: int,
    num_robots: int | None = None,
    env_factory: Callable[..., EnvBase] | None = None,
) -> TransformedEnv:
    """The batched env of ``env_cfg`` wrapped in an (empty) ``TransformedEnv``; :func:`finish_env_stack` appends
    the algorithm's transforms and the loop's ``RewardSum`` / ``StepCounter``."""
    options = OmegaConf.to_container(env_cfg, resolve=True) if isinstance(env_cfg, DictConfig) else dict(env_cfg)
    if num_robots is not None:
        options["num_robots"] = num_robots
    if env_factory is None:
        from tb3nav.envs.nav_env import make_env as env_factory
    return TransformedEnv(env_factory(options, seed=seed), Compose())


def finish_env_stack(env: TransformedEnv, algo: Algorithm) -> TransformedEnv:
    """Append ``algo.env_transforms()`` then ``RewardSum`` (``episode_reward``) and ``StepCounter`` (``step_count``,
    no step limit: the env has its own timeout)."""
    for transform in algo.env_transforms():
        env.append_transform(transform)
    env.append_transform(RewardSum())
    env.append_transform(StepCounter())
    return env


def build_algorithm(algo_cfg: DictConfig, env: TransformedEnv, device: torch.device) -> Algorithm:
    """``algo.builder(algo_cfg, env, device)``; a builder's ValueError (a config it cannot build) is a ConfigError."""
    builder = resolve_callable(algo_cfg.builder)
    try:
        algo = builder(algo_cfg, env, device)
    except ConfigError:
        raise
    except ValueError as error:
        raise ConfigError(one_line(error)) from error
    require(isinstance(algo, Algorithm), "algo.builder", algo_cfg.builder,
            f"it returned a {type(algo).__name__}, not a tb3nav.platform.algorithm.Algorithm")
    return algo


@torch.no_grad()
def collect_batch(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], carried: TensorDictBase,
                  steps: int, *, random_actions: bool, policy_device: torch.device | None = None,
                  ) -> tuple[TensorDictBase, TensorDictBase]:
    """``steps`` env steps from ``carried`` (the next step's input): returns the batch ``[*env.batch_size, steps]``
    and the tensordict to carry into the next batch.

    Random actions (the replay prefill) come from the env's action spec, drawn from torch's global RNG, so that a
    checkpoint's RNG state covers them; otherwise ``policy`` acts under ``ExplorationType.RANDOM``. An episode that
    ends is reset by ``env.step_and_maybe_reset`` inside the batch.
    """
    frames = []
    with set_exploration_type(ExplorationType.RANDOM):
        for _ in range(steps):
            if random_actions:
                carried = env.rand_action(carried)
            elif policy_device is not None and policy_device != env.device:
                carried = policy(carried.to(policy_device)).to(env.device)
            else:
                carried = policy(carried)
            step, carried = env.step_and_maybe_reset(carried)
            frames.append(step)
    return torch.stack(frames, dim=len(env.batch_size)), carried


@dataclass
class WindowStats:
    """Statistics accumulated between two ``train/`` log rows (saved in checkpoints, so a resumed run logs the
    same row it would have logged)."""

    episodes: int = 0
    returns: float = 0.0
    lengths: float = 0.0
    outcomes: dict[str, int] = field(default_factory=lambda: {key: 0 for key in OUTCOMES})
    updates: int = 0
    losses: dict[str, float] = field(default_factory=dict)
    env_steps: int = 0
    collect_s: float = 0.0
    update_s: float = 0.0
    wall_s: float = 0.0

    def add_batch(self, batch: TensorDictBase) -> int:
        nxt = batch["next"]
        done = nxt["done"].squeeze(-1)
        ended = int(done.sum())
        if ended:
            self.returns += float(nxt["episode_reward"].squeeze(-1)[done].sum())
            self.lengths += float(nxt["step_count"].squeeze(-1)[done].sum())
            for key in OUTCOMES:
                self.outcomes[key] += int(nxt[key].squeeze(-1)[done].sum())
        self.episodes += ended
        return ended

    def add_update(self, metrics: Mapping[str, float]) -> None:
        self.updates += 1
        for key, value in metrics.items():
            self.losses[key] = self.losses.get(key, 0.0) + float(value)

    def row(self) -> dict[str, float]:
        out: dict[str, float] = {}
        if self.episodes:
            out["train/episode_return"] = self.returns / self.episodes
            out["train/episode_length"] = self.lengths / self.episodes
            for key in OUTCOMES:
                out[f"train/{key}_rate"] = self.outcomes[key] / self.episodes
        out["train/window_episodes"] = self.episodes
        for key, total in sorted(self.losses.items()):
            out[f"train/{key}"] = total / self.updates
        if self.wall_s > 0:
            out["time/env_steps_per_s"] = self.env_steps / self.wall_s
        if self.collect_s > 0:
            out["time/collect_env_steps_per_s"] = self.env_steps / self.collect_s
        if self.update_s > 0:
            out["time/updates_per_s"] = self.updates / self.update_s
        return out


@dataclass
class LoopState:
    """The loop's counters (all saved in checkpoints)."""

    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    batches: int = 0
    learn_start_env_steps: int = 0
    learn_start_updates: int = 0
    last_log_step: int = 0
    last_eval_step: int = 0
    last_checkpoint_step: int = 0
    best_success_rate: float = -1.0
    elapsed_s: float = 0.0
    wandb_id: str = ""
    window: WindowStats = field(default_factory=WindowStats)
    last_eval: dict[str, Any] = field(default_factory=dict)
    init_from: dict[str, Any] = field(default_factory=dict)  # the warm start's source (warm_start's provenance)
    code: dict[str, Any] = field(default_factory=dict)  # {"commit", "dirty"} of the code since the run started

    def updates_due(self, ratio: float) -> int:
        if self.env_steps < self.learn_start_env_steps:
            return 0
        target = self.learn_start_updates + round((self.env_steps - self.learn_start_env_steps) * ratio)
        return max(0, target - self.updates)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "LoopState":
        data = dict(data)
        data["window"] = WindowStats(**data["window"])
        return cls(**data)


def _crossed(previous: int, now: int, every: int) -> bool:
    return every > 0 and now // every > previous // every


@dataclass
class Run:
    """Everything :func:`build_run` assembles for one training run; ``carried`` is the training env's next input."""

    cfg: DictConfig
    resolved: dict[str, Any]
    run_dir: Path
    device: torch.device
    env: TransformedEnv
    eval_env: TransformedEnv | None
    algo: Algorithm
    replay_buffer: Any
    config_hash: str
    frames_per_batch: int
    random_until: int
    carried: TensorDictBase | None = None

    def close(self) -> None:
        self.env.close()
        if self.eval_env is not None:
            self.eval_env.close()


def build_run(cfg: DictConfig, env_factory: Callable[..., EnvBase] | None = None) -> Run:
    """Seed, and build the env stacks, the algorithm and its replay buffer of a validated config
    (:func:`tb3nav.platform.config.validate_run`). Nothing is written."""
    resolved = OmegaConf.to_container(cfg, resolve=True)
    device = resolve_device(cfg.train.device)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    seed_everything(cfg.seed)
    env = make_env_stack(cfg.env, seed=cfg.seed, env_factory=env_factory)
    algo = build_algorithm(cfg.algo, env, device)
    finish_env_stack(env, algo)
    eval_env = None
    if cfg.train.eval_every > 0 or cfg.train.final_eval:
        eval_env = finish_env_stack(make_env_stack(cfg.env, seed=cfg.seed + EVAL_SEED_OFFSET,
                                                   num_robots=cfg.train.eval_num_robots, env_factory=env_factory), algo)
    num_robots = env.batch_size.numel()
    frames_per_batch = math.ceil(cfg.train.frames_per_batch / num_robots) * num_robots
    # Whole batches of random actions until the prefill is covered, as TorchRL's collectors count init_random_frames.
    random_until = math.ceil(int(algo.prefill_steps) / frames_per_batch) * frames_per_batch
    return Run(cfg, resolved, Path(cfg.run_dir), device, env, eval_env, algo, algo.make_replay_buffer(),
               config_hash(resolved), frames_per_batch, random_until)


# ------------------------------------------------------------------------------------------------- checkpoints
def _buffer_file(env_steps: int) -> str:
    return f"replay_buffer-{env_steps:09d}.pt"


def _env_state(env: TransformedEnv) -> dict[str, Any] | None:
    save = getattr(env.base_env, "checkpoint_state", None)
    return None if save is None else save()


def _checkpoint_state(run: Run, state: LoopState, buffer_file: str | None) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "algo_name": run.cfg.algo.name,
        "config_hash": run.config_hash,
        "config": run.resolved,
        "loop": state.to_dict(),
        "algorithm": run.algo.state_dict(),
        "env_transforms": run.env.transform.state_dict(),  # e.g. an algorithm's observation normaliser
        "env": {"state": _env_state(run.env), "carried": run.carried},
        "rng": capture_rng(),
        "replay_buffer": buffer_file,
    }


def _save_checkpoint(run: Run, state: LoopState, name: str = "last.pt") -> None:
    """Save ``name``; for ``last.pt`` with ``train.checkpoint_replay_buffer``, first the replay buffer to a file named
    by the env step, which ``last.pt`` then names. Older buffer files go only once the new ``last.pt`` is in place:
    a kill, or a failing write, at any point leaves the previous pair whole."""
    buffer_file = None
    if name == "last.pt" and run.cfg.train.checkpoint_replay_buffer:
        buffer_file = _buffer_file(state.env_steps)
        atomic_torch_save({"format": BUFFER_FORMAT, "env_steps": state.env_steps,
                           "state": replay_buffer_state(run.replay_buffer)}, run.run_dir / buffer_file)
    atomic_torch_save(_checkpoint_state(run, state, buffer_file), run.run_dir / name)
    if name == "last.pt":
        for old in run.run_dir.glob("replay_buffer*.pt"):
            if old.name != buffer_file:
                old.unlink(missing_ok=True)
    state.last_checkpoint_step = state.env_steps if name == "last.pt" else state.last_checkpoint_step


def _load_algorithm(run: Run, checkpoint: Mapping[str, Any], path: Path) -> None:
    try:
        run.algo.load_state_dict(checkpoint["algorithm"])
        run.env.transform.load_state_dict(checkpoint["env_transforms"])
    except Exception as error:
        raise CheckpointError(f"checkpoint {path}: does not fit this algorithm ({one_line(error)[:160]}); give "
                              "another run_dir") from error


def _restore_stream(run: Run, checkpoint: Mapping[str, Any]) -> None:
    """The env where the checkpoint left it, and the carried tensordict; an env without ``checkpoint_state`` (or a
    checkpoint without it) restarts its episodes from a reset."""
    saved = checkpoint.get("env") or {}
    load = getattr(run.env.base_env, "load_checkpoint_state", None)
    if saved.get("state") is not None and load is not None and saved.get("carried") is not None:
        load(saved["state"])
        run.carried = saved["carried"].to(run.env.device)
    else:
        log.warning("the env's state is not in the checkpoint: the episodes in flight restart from a reset")
        run.carried = run.env.reset()


def _restore_buffer(run: Run, checkpoint: Mapping[str, Any], state: LoopState, path: Path) -> None:
    name = checkpoint.get("replay_buffer")
    buffer_path = run.run_dir / name if name else None
    if run.cfg.train.checkpoint_replay_buffer and buffer_path is not None and buffer_path.exists():
        saved = torch.load(buffer_path, map_location="cpu", weights_only=False)
        if saved["env_steps"] != state.env_steps:
            raise CheckpointError(f"checkpoint {path}: {buffer_path.name} is at env step {saved['env_steps']}, "
                                  f"last.pt at {state.env_steps}; delete both to start afresh")
        try:
            load_replay_buffer_state(run.replay_buffer, saved["state"])
        except Exception as error:
            raise CheckpointError(f"checkpoint {path}: {buffer_path.name} does not fit this run's replay buffer "
                                  f"({one_line(error)[:160]}); delete it to refill the buffer") from error
    else:
        # No saved data: refill `prefill` env steps before the next update; the count then continues at the ratio.
        state.learn_start_env_steps = max(state.learn_start_env_steps, state.env_steps + int(run.algo.prefill_steps))
        state.learn_start_updates = state.updates


def _resume(run: Run) -> LoopState | None:
    """Load ``last.pt`` if there is one (and ``train.resume``); returns the restored state or ``None``."""
    path = run.run_dir / "last.pt"
    if not path.exists():
        return None
    if not run.cfg.train.resume:
        raise CheckpointError(f"checkpoint {path}: exists but train.resume=false; give another run_dir, or delete "
                              "it to start afresh")
    checkpoint = load_checkpoint(path)  # on CPU: RNG states must stay CPU tensors; modules copy to their device
    added = check_compatible(checkpoint, algo_name=run.cfg.algo.name, config_hash=run.config_hash,
                             config=run.resolved, path=path, defaults=schema_defaults(run.cfg.algo.name))
    if added:
        log.info("%s predates the config fields %s; resuming with their defaults (what the code did then)",
                 path, ", ".join(added))
    _load_algorithm(run, checkpoint, path)
    state = LoopState.from_dict(checkpoint["loop"])
    _restore_buffer(run, checkpoint, state, path)
    _restore_stream(run, checkpoint)
    restore_rng(checkpoint["rng"])  # last: building and loading consumed random numbers the killed run did not
    return state


# -------------------------------------------------------------------------------------------------- evaluation
def _evaluate(run: Run, state: LoopState, logger: MetricLogger, *, final: bool) -> dict:
    cfg, eval_env = run.cfg, run.eval_env
    eval_env.set_seed(cfg.seed + EVAL_SEED_OFFSET)  # the same episodes at every evaluation
    eval_env.transform.load_state_dict(run.env.transform.state_dict())  # the training env's normaliser statistics
    frames: list[np.ndarray] | None = [] if cfg.train.eval_gif else None
    started = time.perf_counter()
    result: EvaluationResult = evaluate_policy(
        eval_env, run.algo.eval_policy, cfg.train.eval_episodes, frames=frames, max_frames=cfg.train.eval_gif_frames,
        seed=cfg.seed + EVAL_SEED_OFFSET,
    )
    seconds = time.perf_counter() - started
    summary = result.summary()
    stem = run.run_dir / "eval" / f"step{state.env_steps:09d}"
    extra = {"env_steps": state.env_steps, "updates": state.updates, "wall_clock_s": state.elapsed_s,
             **({"init_from": state.init_from} if state.init_from else {})}
    result.write(stem, extra=extra)
    logger.log({"train/env_steps": state.env_steps, "train/updates": state.updates,
                **{f"eval/{key}": value for key, value in summary.items() if value is not None},
                "time/eval_s": seconds}, media=_eval_media(logger, frames, stem))
    state.last_eval = {**summary, **extra}
    state.last_eval_step = state.env_steps
    if summary["success_rate"] > state.best_success_rate:
        state.best_success_rate = summary["success_rate"]
        _save_checkpoint(run, state, "best.pt")
    if final:
        result.write(run.run_dir / "eval", extra={**extra, **_code_fields(state), "command": _invocation()})
    _log_evaluation(run, state, summary, final, stem)
    return summary


def _eval_media(logger: MetricLogger, frames: list[np.ndarray] | None, stem: Path) -> dict[str, Any]:
    if not frames:
        return {}
    gif = save_gif(frames, stem.with_suffix(".gif"))
    if logger.wandb_run is None:
        return {}
    import wandb

    return {"eval/video": wandb.Video(str(gif), format="gif")}


def _code_fields(state: LoopState) -> dict[str, Any]:
    """The run's code provenance as ``eval.json`` records it (what ``export_run`` and the report read), and the
    libraries and CPU of the process that writes it."""
    return {"code_commit": state.code.get("commit"), "code_dirty": state.code.get("dirty"),
            "machine": machine_state(torch.get_num_threads())}


def _log_evaluation(run: Run, state: LoopState, summary: Mapping[str, Any], final: bool, stem: Path) -> None:
    """What a user of ``make train`` sees without a terminal (no progress bar): every evaluation, on stdout and in
    ``train.log``."""
    steps_to_goal = summary["mean_steps_success"]
    log.info("%s at env step %d (%d updates, %.0f s): %d episodes, success %.0f %%, collision %.0f %%, "
             "timeout %.0f %%, mean steps to the goal %s; %s", "final evaluation" if final else "evaluation",
             state.env_steps, state.updates, state.elapsed_s, summary["episodes"], 100 * summary["success_rate"],
             100 * summary["collision_rate"], 100 * summary["timeout_rate"],
             "-" if steps_to_goal is None else f"{steps_to_goal:.2f}",
             run.run_dir / "eval.json" if final else stem.with_suffix(".json"))


def _finish_resumed_run(run: Run, state: LoopState, logger: MetricLogger) -> None:
    """A run resumed at (or past) its budget, e.g. stopped right after its last checkpoint or restarted with a
    smaller ``train.total_env_steps``, still gets its final ``eval.json``: the periodic evaluation of this very step
    when there is one (no second row for the same step in the metrics), a fresh evaluation otherwise."""
    periodic = run.run_dir / "eval" / f"step{state.env_steps:09d}"
    if state.last_eval_step == state.env_steps and periodic.with_suffix(".json").exists():
        record = json.loads(periodic.with_suffix(".json").read_text())
        record.update(_code_fields(state), command=_invocation())
        atomic_write_text(run.run_dir / "eval.json", json.dumps(record, indent=1))
        atomic_write_text(run.run_dir / "eval.csv", periodic.with_suffix(".csv").read_text())
    else:
        _evaluate(run, state, logger, final=True)


# -------------------------------------------------------------------------------------------------------- loop
def _collect(run: Run, state: LoopState) -> TensorDictBase:
    batch, run.carried = collect_batch(
        run.env, run.algo.collect_policy, run.carried, run.frames_per_batch // run.env.batch_size.numel(),
        random_actions=state.env_steps < run.random_until, policy_device=run.device)
    steps = batch.numel()
    state.env_steps += steps
    state.window.env_steps += steps
    state.batches += 1
    state.episodes += state.window.add_batch(batch)
    return batch


def _learn(run: Run, state: LoopState, batch: TensorDictBase) -> None:
    run.replay_buffer.extend(batch)
    run.algo.on_collected(batch, state.env_steps)
    for _ in range(state.updates_due(float(run.algo.updates_per_env_step))):
        state.window.add_update(run.algo.update(run.replay_buffer.sample()))
        state.updates += 1


def _log_train_row(state: LoopState, logger: MetricLogger, progress) -> None:
    row = {"train/env_steps": state.env_steps, "train/updates": state.updates, "train/episodes": state.episodes,
           **state.window.row(), "time/elapsed_s": state.elapsed_s}
    logger.log(row)
    _update_progress(progress, state, row)
    state.window = WindowStats()
    state.last_log_step = state.env_steps


def _train_iteration(run: Run, state: LoopState, logger: MetricLogger, progress) -> None:
    """One batch: collect, learn, then log, evaluate and checkpoint where their intervals are crossed."""
    cfg, previous = run.cfg.train, state.env_steps
    started = time.perf_counter()
    batch = _collect(run, state)
    collected = time.perf_counter()
    _learn(run, state, batch)
    learned = time.perf_counter()
    state.window.collect_s += collected - started
    state.window.update_s += learned - collected
    state.window.wall_s += learned - started
    state.elapsed_s += learned - started
    final = state.env_steps >= cfg.total_env_steps
    if _crossed(previous, state.env_steps, run.cfg.logger.log_every) or final:
        _log_train_row(state, logger, progress)
    if run.eval_env is not None and (_crossed(previous, state.env_steps, cfg.eval_every) or (final and cfg.final_eval)):
        _evaluate(run, state, logger, final=final)
    state.elapsed_s += time.perf_counter() - learned  # evaluation time counts in the run's wall clock
    if _crossed(previous, state.env_steps, cfg.checkpoint_every) or final:
        _save_checkpoint(run, state)
    if progress is not None:
        progress.update(state.env_steps - progress.n)


class _RunRecord:
    """The files a started run keeps in its directory besides checkpoints: ``config.yaml``, ``train.log`` (every
    log record of the run), the metric files and the wandb run. Entered only once the run directory is claimed and
    the checkpoint (if any) restored, so a command that fails before leaves them as they were."""

    def __init__(self, run: Run, state: LoopState, resumed: bool):
        self.run, self.state, self.resumed = run, state, resumed
        self.handler = logging.FileHandler(run.run_dir / "train.log")
        self.handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))

    def __enter__(self) -> MetricLogger:
        run, state, cfg = self.run, self.state, self.run.cfg
        logging.getLogger().addHandler(self.handler)
        atomic_write_text(run.run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.create(run.resolved)))
        self.logger = MetricLogger(run.run_dir)
        dropped = self.logger.truncate_after(state.env_steps)
        if self.resumed:
            log.info("resumed %s at env step %d (%d updates); dropped %d metric rows past it",
                     run.run_dir, state.env_steps, state.updates, dropped)
        if cfg.logger.wandb:
            if not state.wandb_id:
                state.wandb_id = secrets.token_hex(4)  # os.urandom: leaves the seeded RNGs untouched
            self.logger.wandb_run = start_wandb(run.run_dir, run_id=state.wandb_id, name=cfg.run_name,
                                                project=cfg.logger.project, mode=cfg.logger.wandb_mode,
                                                config=run.resolved)
        return self.logger

    def __exit__(self, *exc_info) -> None:
        self.logger.close()
        logging.getLogger().removeHandler(self.handler)
        self.handler.close()


def _warm_start(run: Run) -> dict[str, Any]:
    """A fresh run's ``train.init_from``: the source's networks (and what the options add) loaded into the run's
    algorithm and env; returns the provenance (empty without ``init_from``)."""
    train_cfg = run.cfg.train
    if not train_cfg.init_from:
        return {}
    provenance = warm_start(run.algo, run.env, train_cfg.init_from, algo_name=run.cfg.algo.name,
                            optimizers=train_cfg.init_optimizers, normalizers=train_cfg.init_normalizers)
    log.info("%s starts from %s (sha256 %s, env step %d, stage %s)", run.run_dir, provenance["path"],
             provenance["sha256"][:12], provenance["env_steps"], provenance["stage"])
    return provenance


def _run_loop(run: Run, state: LoopState | None, init_from: Mapping[str, Any]) -> LoopState:
    resumed = state is not None
    if state is None:
        state = LoopState(learn_start_env_steps=int(run.algo.prefill_steps), init_from=dict(init_from))
        run.carried = run.env.reset()
    state.code = continued_code_state(state.code)
    total = int(run.cfg.train.total_env_steps)
    with _RunRecord(run, state, resumed) as logger:
        progress = _progress_bar(run.cfg, total, state.env_steps)
        try:
            while state.env_steps < total:
                _train_iteration(run, state, logger, progress)
            if run.eval_env is not None and run.cfg.train.final_eval and not (run.run_dir / "eval.json").exists():
                _finish_resumed_run(run, state, logger)
        finally:
            if progress is not None:
                progress.close()
    return state


def train(cfg: DictConfig, env_factory: Callable[..., EnvBase] | None = None) -> dict[str, Any]:
    """Run (or resume) the training run described by ``cfg``; returns the loop's final state as a dict
    (``env_steps``, ``updates``, ``episodes``, ``last_eval``, ...).

    The config is validated before anything is built, and the run directory claimed (one run per directory) and
    its checkpoint (or, for a fresh run, ``train.init_from``'s) read before anything is written: a command that
    fails on either leaves no trace. A chain (``train.curriculum``) runs through
    :func:`tb3nav.platform.curriculum.train_curriculum`.

    Args:
        cfg: a composed config (see :mod:`tb3nav.platform.config`).
        env_factory: ``factory(options: dict, seed=...) -> EnvBase`` (default: ``tb3nav.envs.nav_env.make_env``).
    """
    cfg = validate_run(cfg)
    require(not cfg.train.curriculum, "train.curriculum", list(cfg.train.curriculum or []),
            "a chain runs through tb3nav.platform.curriculum.train_curriculum (as tb3nav-train does)")
    finished = _finished_summary(cfg)
    if finished is not None:  # e.g. a sweep run again: its finished runs are skipped, nothing is built or written
        log.info("%s already finished at env step %d (success %.0f %%); nothing to do", cfg.run_dir,
                 finished["env_steps"], 100 * finished["success_rate"])
        return finished
    run = build_run(cfg, env_factory)
    try:
        with RunDirectory(run.run_dir) as claim:
            state = _resume(run)  # a checkpoint in the run directory wins over train.init_from
            init_from = _warm_start(run) if state is None else {}
            claim.start()
            return _run_loop(run, state, init_from).to_dict()
    finally:
        run.close()


def _finished_summary(cfg: DictConfig) -> dict[str, Any] | None:
    """The final evaluation of the run in ``cfg.run_dir`` when it already reached ``train.total_env_steps`` with this
    very config (the checkpoint's config hash), else ``None``."""
    run_dir = Path(cfg.run_dir)
    summary, last = run_dir / "eval.json", run_dir / "last.pt"
    if not (cfg.train.final_eval and summary.is_file() and last.is_file()):
        return None
    checkpoint = load_checkpoint(last)
    if (checkpoint["loop"]["env_steps"] < cfg.train.total_env_steps
            or checkpoint["config_hash"] != config_hash(OmegaConf.to_container(cfg, resolve=True))):
        return None
    return json.loads(summary.read_text())


def _progress_bar(cfg: DictConfig, total: int, initial: int):
    if not cfg.logger.progress_bar or not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # a declared dependency; without it the run goes on without a bar
        log.warning("tqdm is not installed: no progress bar (pip install tqdm)")
        return None

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, desc=str(cfg.run_name))


def _update_progress(progress, state: LoopState, row: Mapping[str, Any]) -> None:
    if progress is None:
        return
    postfix = {"episodes": state.episodes}
    if "train/success_rate" in row:
        postfix["success"] = f"{row['train/success_rate']:.2f}"
    if "time/env_steps_per_s" in row:
        postfix["steps/s"] = f"{row['time/env_steps_per_s']:.0f}"
    if state.last_eval:
        postfix["eval_success"] = f"{state.last_eval['success_rate']:.2f}"
    progress.set_postfix(postfix, refresh=False)


@dataclass
class RestoredRun:
    """What :func:`restore_checkpoint` rebuilds: the checkpoint's contents, its (resolved) config, a fresh env stack
    with the algorithm's transforms, the algorithm with the saved weights, and the env seed used."""

    state: dict[str, Any]
    cfg: DictConfig
    env: TransformedEnv
    algo: Algorithm
    seed: int


def restore_checkpoint(
    checkpoint: str | Path,
    *,
    num_robots: int | None = None,
    seed: int | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> RestoredRun:
    """Rebuild the env and the algorithm of a checkpoint written by :func:`train` and load its weights.

    ``env_overrides`` change the training env's options; ``seed`` defaults to the training seed +
    :data:`EVAL_SEED_OFFSET`. A checkpoint that does not fit the algorithm its config names raises
    :class:`CheckpointError`; an override the env does not have, a ConfigError. The caller closes ``env``.
    """
    from tb3nav.envs.nav_env import NavEnvConfig

    path = Path(checkpoint)
    state = load_checkpoint(path)
    cfg = OmegaConf.create(state["config"])
    if env_overrides:
        cfg.env = OmegaConf.merge(cfg.env, dict(env_overrides))
    as_schema(cfg.env, NavEnvConfig, "env")
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    torch_device = resolve_device(device)
    seed_everything(seed)
    env = make_env_stack(cfg.env, seed=seed, num_robots=num_robots)
    try:
        algo = build_algorithm(cfg.algo, env, torch_device)
        finish_env_stack(env, algo)
        algo.load_state_dict(state["algorithm"])
        env.transform.load_state_dict(state["env_transforms"])
    except Exception as error:
        env.close()
        if isinstance(error, ConfigError):
            raise
        raise CheckpointError(f"checkpoint {path}: does not fit its algorithm ({one_line(error)[:160]}); give "
                              "another checkpoint") from error
    return RestoredRun(state, cfg, env, algo, seed)
