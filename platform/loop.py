"""The one training loop of tb3nav: collect, store, update, log, evaluate, checkpoint. It never asks which
algorithm it runs; everything algorithm-specific comes through :class:`tb3nav.platform.algorithm.Algorithm`.

One iteration::

    batch = next(collector)                  # [N, T] from the batched env (random actions during the prefill,
                                             #  then algo.collect_policy under ExplorationType.RANDOM)
    replay_buffer.extend(batch)              # the algorithm's buffer (flat, or sequences via SliceSampler)
    algo.on_collected(batch, env_steps)
    for _ in range(updates_due): algo.update(replay_buffer.sample())
    log / evaluate / checkpoint when their intervals are crossed

Update ratio: after the prefill, the total number of updates is always
``learn_start_updates + round((env_steps - learn_start_env_steps) * algo.updates_per_env_step)`` (an exact running
count, so the ratio holds for any number of robots and any batch size; no burst for the prefill itself).
``learn_start_env_steps`` is ``algo.prefill_steps`` for a fresh run.

The collector is synchronous: collection and learning alternate, so the learner may use every core without
fighting the simulator (shared/notes/performance.md: a 2-thread learner beside a busy core is ~10x slower).

Resume: ``<run_dir>/last.pt`` holds the algorithm's state, the loop's counters and statistics, every RNG state
(torch, numpy, python, the env's generators) and, if ``train.checkpoint_replay_buffer``, the replay buffer
(``replay_buffer.pt``). A restarted run loads it, truncates ``metrics.jsonl``/``.csv`` to the checkpoint's step
and continues; the episodes that were running at the checkpoint restart from a reset. Without a saved replay
buffer the run first refills ``algo.prefill_steps`` env steps with its current policy, then updates continue at
the same ratio.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import secrets
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType

from tb3nav.platform.algorithm import Algorithm
from tb3nav.platform.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    capture_rng,
    check_compatible,
    load_checkpoint,
    load_replay_buffer_state,
    replay_buffer_state,
    restore_rng,
    CHECKPOINT_FORMAT,
)
from tb3nav.platform.config import apply_algo_preset, config_hash, resolve_callable, schema_defaults, validate_config
from tb3nav.envs.render import save_gif
from tb3nav.platform.evaluation import OUTCOMES, EvaluationResult, evaluate_policy
from tb3nav.platform.metrics import MetricLogger, start_wandb

__all__ = [
    "train",
    "evaluate_checkpoint",
    "restore_checkpoint",
    "RestoredRun",
    "build_run",
    "make_env_stack",
    "resolve_device",
    "seed_everything",
    "LoopState",
    "WindowStats",
    "EVAL_SEED_OFFSET",
]

log = logging.getLogger(__name__)


def _invocation() -> str:
    """The command line that started this process, as a user would type it again (``python -m <module> ...`` for a
    module run, the script's name otherwise)."""
    if not sys.argv:
        return ""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name:
        return shlex.join(["python", "-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]])
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])

#: The evaluation env's seed is ``seed + EVAL_SEED_OFFSET``: its own goal stream, the same at every evaluation.
EVAL_SEED_OFFSET = 1_000_003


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
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r} but CUDA is not available; use 'cpu' or 'auto'")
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
    """Everything :func:`build_run` assembles for one training run."""

    cfg: DictConfig
    resolved: dict[str, Any]
    run_dir: Path
    device: torch.device
    env: TransformedEnv
    algo: Algorithm
    replay_buffer: Any
    config_hash: str


def build_run(cfg: DictConfig, env_factory: Callable[..., EnvBase] | None = None) -> Run:
    """Apply the algo preset, validate, seed, and build the env stack, the algorithm and its replay buffer."""
    cfg = apply_algo_preset(cfg)
    validate_config(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    device = resolve_device(cfg.train.device)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    seed_everything(cfg.seed)
    env = make_env_stack(cfg.env, seed=cfg.seed, env_factory=env_factory)
    builder = resolve_callable(cfg.algo.builder)
    algo = builder(cfg.algo, env, device)
    if not isinstance(algo, Algorithm):
        raise TypeError(f"algo.builder={cfg.algo.builder!r} returned {type(algo).__name__}, not an Algorithm")
    finish_env_stack(env, algo)
    return Run(cfg, resolved, Path(cfg.run_dir), device, env, algo, algo.make_replay_buffer(), config_hash(resolved))


def _checkpoint_state(run: Run, state: LoopState) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "algo_name": run.cfg.algo.name,
        "config_hash": run.config_hash,
        "config": run.resolved,
        "loop": state.to_dict(),
        "algorithm": run.algo.state_dict(),
        "env_transforms": run.env.transform.state_dict(),  # e.g. an algorithm's observation normaliser
        "rng": capture_rng(run.env),
    }


def _save_checkpoint(run: Run, state: LoopState, name: str = "last.pt") -> None:
    if name == "last.pt" and run.cfg.train.checkpoint_replay_buffer:
        # The buffer first: a kill between the two writes leaves a buffer newer than last.pt, which resume
        # detects through the step recorded next to it.
        buffer_state = replay_buffer_state(run.replay_buffer)
        atomic_torch_save({"env_steps": state.env_steps, "state": buffer_state}, run.run_dir / "replay_buffer.pt")
    atomic_torch_save(_checkpoint_state(run, state), run.run_dir / name)


def _resume(run: Run) -> LoopState | None:
    """Load ``last.pt`` if there is one (and ``train.resume``); returns the restored state or ``None``."""
    path = run.run_dir / "last.pt"
    if not path.exists():
        return None
    if not run.cfg.train.resume:
        raise CheckpointError(
            f"{str(path)!r} exists but train.resume=false; use another run_dir (or delete it) to start afresh"
        )
    checkpoint = load_checkpoint(path)  # on CPU: RNG states must stay CPU tensors; modules copy to their device
    added = check_compatible(checkpoint, algo_name=run.cfg.algo.name, config_hash=run.config_hash,
                             config=run.resolved, path=path, defaults=schema_defaults(run.cfg.algo.name))
    if added:
        log.info("%s predates the config fields %s; resuming with their defaults (what the code did then)",
                 path, ", ".join(added))
    try:
        run.algo.load_state_dict(checkpoint["algorithm"])
    except Exception as error:
        raise CheckpointError(f"checkpoint {str(path)!r} does not fit this algorithm: {error}") from error
    try:
        run.env.transform.load_state_dict(checkpoint["env_transforms"])
    except Exception as error:
        raise CheckpointError(f"checkpoint {str(path)!r}: env transforms do not match: {error}") from error
    state = LoopState.from_dict(checkpoint["loop"])
    restore_rng(checkpoint["rng"], run.env)
    buffer_path = run.run_dir / "replay_buffer.pt"
    prefill = int(run.algo.prefill_steps)
    if run.cfg.train.checkpoint_replay_buffer and buffer_path.exists():
        saved = torch.load(buffer_path, map_location="cpu", weights_only=False)
        if saved["env_steps"] != state.env_steps:
            raise CheckpointError(
                f"{str(buffer_path)!r} is at env step {saved['env_steps']}, last.pt at {state.env_steps}"
            )
        try:
            load_replay_buffer_state(run.replay_buffer, saved["state"])
        except Exception as error:
            raise CheckpointError(f"{str(buffer_path)!r} does not fit this run's replay buffer: {error}") from error
    else:
        # No saved data: refill `prefill` env steps before the next update; the count then continues at the ratio.
        state.learn_start_env_steps = max(state.learn_start_env_steps, state.env_steps + prefill)
        state.learn_start_updates = state.updates
    return state


def _evaluate(run: Run, eval_env: TransformedEnv, state: LoopState, logger: MetricLogger, *, final: bool) -> dict:
    cfg = run.cfg
    eval_env.set_seed(cfg.seed + EVAL_SEED_OFFSET)  # the same episodes at every evaluation
    eval_env.transform.load_state_dict(run.env.transform.state_dict())  # the training env's normaliser statistics
    frames: list[np.ndarray] | None = [] if cfg.train.eval_gif else None
    started = time.perf_counter()
    result: EvaluationResult = evaluate_policy(
        eval_env, run.algo.eval_policy, cfg.train.eval_episodes, frames=frames, max_frames=cfg.train.eval_gif_frames
    )
    seconds = time.perf_counter() - started
    summary = result.summary()
    stem = run.run_dir / "eval" / f"step{state.env_steps:09d}"
    extra = {"env_steps": state.env_steps, "updates": state.updates, "wall_clock_s": state.elapsed_s}
    result.write(stem, extra=extra)
    media = {}
    if frames:
        gif = save_gif(frames, stem.with_suffix(".gif"))
        if logger.wandb_run is not None:
            import wandb

            media["eval/video"] = wandb.Video(str(gif), format="gif")
    row = {"train/env_steps": state.env_steps, "train/updates": state.updates}
    row.update({f"eval/{key}": value for key, value in summary.items() if value is not None})
    row["time/eval_s"] = seconds
    logger.log(row, media=media)
    state.last_eval = {**summary, **extra}
    if summary["success_rate"] > state.best_success_rate:
        state.best_success_rate = summary["success_rate"]
        _save_checkpoint(run, state, "best.pt")
    if final:
        command = _invocation()
        result.write(run.run_dir / "eval", extra={**extra, "command": command})
    # what a user of ``make train`` sees without a terminal (no progress bar): every evaluation, on stdout and in
    # train.log (Hydra's job logging)
    steps_to_goal = summary["mean_steps_success"]
    log.info("%s at env step %d (%d updates, %.0f s): %d episodes, success %.0f %%, collision %.0f %%, "
             "timeout %.0f %%, mean steps to the goal %s; %s", "final evaluation" if final else "evaluation",
             state.env_steps, state.updates, state.elapsed_s, summary["episodes"], 100 * summary["success_rate"],
             100 * summary["collision_rate"], 100 * summary["timeout_rate"],
             "-" if steps_to_goal is None else f"{steps_to_goal:.2f}",
             run.run_dir / "eval.json" if final else stem.with_suffix(".json"))
    return summary


def _finish_resumed_run(run: Run, eval_env: TransformedEnv, state: LoopState, logger: MetricLogger) -> None:
    """A run resumed at (or past) its budget, e.g. stopped right after its last checkpoint or restarted with a
    smaller ``train.total_env_steps``, still gets its final ``eval.json``: the periodic evaluation of this very step
    when there is one (no second row for the same step in the metrics), a fresh evaluation otherwise."""
    periodic = run.run_dir / "eval" / f"step{state.env_steps:09d}"
    if state.last_eval_step == state.env_steps and periodic.with_suffix(".json").exists():
        record = json.loads(periodic.with_suffix(".json").read_text())
        record["command"] = _invocation()
        (run.run_dir / "eval.json").write_text(json.dumps(record, indent=1))
        shutil.copyfile(periodic.with_suffix(".csv"), run.run_dir / "eval.csv")
    else:
        _evaluate(run, eval_env, state, logger, final=True)


def train(cfg: DictConfig, env_factory: Callable[..., EnvBase] | None = None) -> dict[str, Any]:
    """Run (or resume) the training run described by ``cfg``; returns the loop's final state as a dict
    (``env_steps``, ``updates``, ``episodes``, ``last_eval``, ...).

    Args:
        cfg: a composed config (see :mod:`tb3nav.platform.config`).
        env_factory: ``factory(options: dict, seed=...) -> EnvBase`` (default: ``tb3nav.envs.nav_env.make_env``).
    """
    run = build_run(cfg, env_factory)
    cfg = run.cfg
    run.run_dir.mkdir(parents=True, exist_ok=True)
    algo, env = run.algo, run.env

    state = _resume(run)  # before anything is written: a mismatched checkpoint leaves the run dir untouched
    (run.run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(run.resolved)))
    resumed = state is not None
    if state is None:
        state = LoopState(learn_start_env_steps=int(algo.prefill_steps))
    logger = MetricLogger(run.run_dir)
    dropped = logger.truncate_after(state.env_steps)
    if resumed:
        log.info("resumed %s at env step %d (%d updates); dropped %d metric rows past it",
                 run.run_dir, state.env_steps, state.updates, dropped)
    if cfg.logger.wandb:
        if not state.wandb_id:
            state.wandb_id = secrets.token_hex(4)  # os.urandom: leaves the seeded RNGs untouched
        logger.wandb_run = start_wandb(run.run_dir, run_id=state.wandb_id, name=cfg.run_name,
                                       project=cfg.logger.project, mode=cfg.logger.wandb_mode, config=run.resolved)

    total = int(cfg.train.total_env_steps)
    num_robots = env.batch_size[0]
    frames_per_batch = math.ceil(cfg.train.frames_per_batch / num_robots) * num_robots
    random_frames = max(0, int(algo.prefill_steps) - state.env_steps)
    random_frames = math.ceil(random_frames / frames_per_batch) * frames_per_batch
    eval_env = None
    if cfg.train.eval_every > 0 or cfg.train.final_eval:
        eval_env = make_env_stack(cfg.env, seed=cfg.seed + EVAL_SEED_OFFSET, num_robots=cfg.train.eval_num_robots,
                                  env_factory=env_factory)
        finish_env_stack(eval_env, algo)

    progress = _progress_bar(cfg, total, state.env_steps)
    collector = None
    if state.env_steps < total:
        collector = Collector(
            env,
            algo.collect_policy,
            frames_per_batch=frames_per_batch,
            total_frames=-1,
            init_random_frames=random_frames or None,
            exploration_type=ExplorationType.RANDOM,
            policy_device=run.device,
            env_device=env.device,
            storing_device=env.device,
            # The algorithm declares every transform it needs in env_transforms(); nothing is added behind it.
            auto_register_policy_transforms=False,
        )
    ratio = float(algo.updates_per_env_step)
    iterator = iter(collector) if collector is not None else iter(())
    tick = time.perf_counter()
    try:
        while state.env_steps < total:
            previous_steps = state.env_steps
            batch = next(iterator)
            collected_at = time.perf_counter()
            state.window.collect_s += collected_at - tick
            steps = batch.numel()
            state.env_steps += steps
            state.window.env_steps += steps
            state.batches += 1
            state.episodes += state.window.add_batch(batch)
            run.replay_buffer.extend(batch)
            algo.on_collected(batch, state.env_steps)

            due = state.updates_due(ratio)
            for _ in range(due):
                state.window.add_update(algo.update(run.replay_buffer.sample()))
                state.updates += 1
            if due:
                collector.update_policy_weights_()
            now = time.perf_counter()
            state.window.update_s += now - collected_at
            state.window.wall_s += now - tick
            state.elapsed_s += now - tick

            final = state.env_steps >= total
            if _crossed(previous_steps, state.env_steps, cfg.logger.log_every) or final:
                row = {"train/env_steps": state.env_steps, "train/updates": state.updates,
                       "train/episodes": state.episodes, **state.window.row(), "time/elapsed_s": state.elapsed_s}
                logger.log(row)
                _update_progress(progress, state, row)
                state.window = WindowStats()
                state.last_log_step = state.env_steps
            if eval_env is not None and (_crossed(previous_steps, state.env_steps, cfg.train.eval_every)
                                         or (final and cfg.train.final_eval)):
                _evaluate(run, eval_env, state, logger, final=final)
                state.last_eval_step = state.env_steps
            evaluated = time.perf_counter()
            state.elapsed_s += evaluated - now  # evaluation time counts in the run's wall clock
            if _crossed(previous_steps, state.env_steps, cfg.train.checkpoint_every) or final:
                _save_checkpoint(run, state)
                state.last_checkpoint_step = state.env_steps
            tick = time.perf_counter()  # evaluation and checkpoint time is not collection time
            state.elapsed_s += tick - evaluated
            if progress is not None:
                progress.update(state.env_steps - progress.n)
        if eval_env is not None and cfg.train.final_eval and not (run.run_dir / "eval.json").exists():
            _finish_resumed_run(run, eval_env, state, logger)
    finally:
        if collector is not None:
            collector.shutdown(close_env=False)
        if progress is not None:
            progress.close()
        logger.close()
        env.close()
        if eval_env is not None:
            eval_env.close()
    return state.to_dict()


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


def _typed_algo_config(algo_cfg: DictConfig) -> DictConfig:
    """Re-attach the registered schema of a checkpoint's (plain) algo config, so builders see typed fields."""
    from tb3nav.platform.config import ALGO_SCHEMAS, import_algorithm_modules

    import_algorithm_modules()
    schema = ALGO_SCHEMAS.get(algo_cfg.name)
    if schema is None:
        return algo_cfg
    return OmegaConf.merge(OmegaConf.structured(schema), algo_cfg)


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
    :class:`CheckpointError`. The caller closes ``env``.
    """
    path = Path(checkpoint)
    state = load_checkpoint(path)
    cfg = OmegaConf.create(state["config"])
    if env_overrides:
        cfg.env = OmegaConf.merge(cfg.env, dict(env_overrides))
    seed = cfg.seed + EVAL_SEED_OFFSET if seed is None else seed
    torch_device = resolve_device(device)
    seed_everything(seed)
    env = make_env_stack(cfg.env, seed=seed, num_robots=num_robots)
    algo = resolve_callable(cfg.algo.builder)(_typed_algo_config(cfg.algo), env, torch_device)
    finish_env_stack(env, algo)
    try:
        algo.load_state_dict(state["algorithm"])
        env.transform.load_state_dict(state["env_transforms"])
    except Exception as error:
        env.close()
        raise CheckpointError(f"checkpoint {str(path)!r} does not fit its algorithm: {error}") from error
    return RestoredRun(state, cfg, env, algo, seed)


def evaluate_checkpoint(
    checkpoint: str | Path,
    *,
    episodes: int = 100,
    num_robots: int | None = None,
    seed: int | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
    out: str | Path | None = None,
    gif: bool = False,
    gif_frames: int = 300,
) -> dict[str, Any]:
    """Evaluate the deterministic policy of a checkpoint written by :func:`train` on ``episodes`` episodes.

    Writes ``<out>.csv`` (one row per episode) and ``<out>.json`` (summary, per-episode list); ``out`` defaults to
    ``<checkpoint dir>/evaluate_<checkpoint name>``. ``env_overrides`` change the training env's options (e.g.
    another ``stage``); ``seed`` defaults to the training seed + :data:`EVAL_SEED_OFFSET` (the episodes the
    periodic evaluation used). Returns the summary plus ``checkpoint``, ``env_steps`` and the output paths.
    """
    path = Path(checkpoint)
    restored = restore_checkpoint(path, num_robots=num_robots, seed=seed, env_overrides=env_overrides, device=device)
    state, cfg, env, algo, seed = restored.state, restored.cfg, restored.env, restored.algo, restored.seed
    frames: list[np.ndarray] | None = [] if gif else None
    try:
        result = evaluate_policy(env, algo.eval_policy, episodes, frames=frames, max_frames=gif_frames)
    finally:
        env.close()
    stem = Path(out) if out is not None else path.parent / f"evaluate_{path.stem}"
    extra = {"checkpoint": str(path), "env_steps": state["loop"]["env_steps"], "seed": seed,
             "env": OmegaConf.to_container(cfg.env, resolve=True)}
    csv_path, json_path = result.write(stem, extra=extra)
    summary = {**result.summary(), **extra, "csv": str(csv_path), "json": str(json_path)}
    if frames:
        summary["gif"] = str(save_gif(frames, stem.with_suffix(".gif")))
    return summary
