"""Typed schemas of the Hydra config tree (``conf/``) and the algorithm schema registry.

The tree has four groups and a few root keys::

    env/         NavEnvConfig (tb3nav.envs.nav_env), one file per stage: stage1.yaml ... stage6.yaml
    algo/        one AlgoConfig subclass per algorithm, registered by its module (sac, ddpg, td3, dreamerv3, ...)
    logger/      LoggerConfig: JSONL + CSV always, wandb offline by default
    experiment/  ``# @package _global_`` override files (debug, paper, ...)
    train        TrainConfig: step budget, intervals, evaluation, checkpoints, device, threads
    seed, runs_root, run_name, run_dir

Every algorithm module defines a dataclass that subclasses :class:`AlgoConfig` and registers it with
:func:`register_algo_schema`; ``conf/algo/<name>.yaml`` then lists ``<name>_schema`` first in its defaults, so a
wrong field or a wrong type is a Hydra error naming the field. :func:`register_configs` puts every schema in
Hydra's ``ConfigStore``; the recipes call it before composing.

Example::

    from hydra import compose, initialize_config_module
    from tb3nav.platform.config import register_configs

    register_configs()
    with initialize_config_module("tb3nav.conf", version_base="1.3"):
        cfg = compose("config", overrides=["algo=sac", "env=stage1", "experiment=debug"])
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
from dataclasses import MISSING as MISSING_DEFAULT
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

__all__ = [
    "AlgoConfig",
    "register_algo_schema",
    "ALGO_SCHEMAS",
    "ALGORITHM_MODULES",
    "LoggerConfig",
    "TrainConfig",
    "RunConfig",
    "import_algorithm_modules",
    "register_configs",
    "resolve_callable",
    "apply_algo_preset",
    "validate_config",
    "config_hash",
    "schema_defaults",
    "HASH_EXCLUDED_KEYS",
]

#: Modules whose import registers algorithm schemas (imported by the recipes before composing the config).
ALGORITHM_MODULES: list[str] = ["tb3nav.modules.model_free", "tb3nav.modules.dreamer"]

#: name -> schema dataclass, filled by :func:`register_algo_schema`.
ALGO_SCHEMAS: dict[str, type] = {}


@dataclass
class AlgoConfig:
    """Fields every algorithm config has.

    Attributes:
        name: the algorithm's name (for run names and logs only; the loop never branches on it).
        builder: ``"package.module:function"``; ``function(cfg, env, device) -> tb3nav.platform.algorithm.Algorithm``.
        presets: named partial overrides of this config (e.g. ``debug``: tiny sizes for CI), applied by the
            platform when ``train.algo_preset`` names one.
    """

    name: str = "???"
    builder: str = "???"
    presets: dict[str, Any] = field(default_factory=dict)


def register_algo_schema(name: str, schema: type) -> type:
    """Register ``schema`` (a dataclass subclassing :class:`AlgoConfig`) as ``algo/<name>_schema``."""
    if not issubclass(schema, AlgoConfig):
        raise TypeError(f"{schema!r} must subclass AlgoConfig")
    ALGO_SCHEMAS[name] = schema
    _store_algo_schema(name, schema)
    return schema


@dataclass
class LoggerConfig:
    """Where metrics go. JSONL and CSV files in the run directory are always written.

    Attributes:
        wandb: also log to a wandb run (config, scalars, evaluation videos).
        wandb_mode: ``offline`` (default; no network, no account), ``online`` or ``disabled``. The ``WANDB_MODE``
            environment variable, when set, wins.
        project: wandb project name.
        log_every: env steps between two ``train/`` rows (rounded to collector batches).
        progress_bar: show a tqdm bar (env steps, episodes, success rate, speed); off when stderr is not a tty.
    """

    wandb: bool = True
    wandb_mode: str = "offline"
    project: str = "tb3nav"
    log_every: int = 1_000
    progress_bar: bool = True


@dataclass
class TrainConfig:
    """Budget, intervals, evaluation, checkpoints and hardware of one training run.

    Attributes:
        total_env_steps: env steps to collect (one env step = one robot's transition).
        frames_per_batch: env steps per collector batch; rounded up to a multiple of ``env.num_robots``.
        eval_every: env steps between two periodic evaluations (0: only the final one).
        eval_episodes: completed episodes per evaluation.
        eval_num_robots: robots of the evaluation env (``None``: as ``env.num_robots``).
        final_eval: evaluate once more at the end of training.
        eval_gif: save the first evaluation frames of each evaluation as a GIF (and log it to wandb as video).
        eval_gif_frames: the most frames per GIF.
        checkpoint_every: env steps between two ``last.pt`` checkpoints (0: only at the end).
        checkpoint_replay_buffer: also save the replay buffer (``replay_buffer.pt``, only the rows written so far)
            with each ``last.pt``, so a resumed run continues on the same data and loses nothing. On by default;
            ``false`` saves disk (360 beams: ~3 kB per stored transition) at a price: a resumed run then refills
            the buffer with ``algo.prefill_steps`` env steps of its current policy before its next update, and
            the update count continues at the same ratio.
        resume: restart from ``<run_dir>/last.pt`` when it exists (the same command resumes a killed run).
            ``False`` with a checkpoint present is an error, never a silent fresh start over old files.
        algo_preset: name of an entry of ``algo.presets`` to merge into ``algo`` (e.g. ``debug``).
        device: ``cpu``, ``cuda``, ``cuda:<k>`` or ``auto`` (cuda when available) for the algorithm.
        threads: torch intra-op threads (the learner alternates with collection, so it may use every core).
    """

    total_env_steps: int = 100_000
    frames_per_batch: int = 64
    eval_every: int = 5_000
    eval_episodes: int = 100
    eval_num_robots: Optional[int] = None
    final_eval: bool = True
    eval_gif: bool = False
    eval_gif_frames: int = 300
    checkpoint_every: int = 5_000
    checkpoint_replay_buffer: bool = True
    resume: bool = True
    algo_preset: Optional[str] = None
    device: str = "cpu"
    threads: int = 2


@dataclass
class RunConfig:
    """The root of the tree (``config.yaml`` lists ``run_schema`` first). ``env`` and ``algo`` are typed by
    their groups' schemas (``env/nav_env_schema``, ``algo/<name>_schema``)."""

    env: Any = MISSING
    algo: Any = MISSING
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    seed: int = 0
    runs_root: str = "runs"
    run_name: str = "${algo.name}/stage${env.stage}-beams${env.beams}-seed${seed}"
    run_dir: str = "${runs_root}/${run_name}"


def _store_algo_schema(name: str, schema: type) -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(group="algo", name=f"{name}_schema", node=schema)


def import_algorithm_modules(modules: list[str] | None = None) -> list[str]:
    """Import every module of ``ALGORITHM_MODULES`` that exists, so that their schemas register.

    A module that does not exist (yet) is skipped; any other import error of a module that exists propagates.
    Returns the imported module names.
    """
    imported = []
    for name in ALGORITHM_MODULES if modules is None else modules:
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name)
        imported.append(name)
    return imported


def register_configs() -> None:
    """Put every schema in Hydra's ConfigStore: ``run_schema``, ``env/nav_env_schema``, ``logger/logger_schema``,
    ``algo/<name>_schema`` for each registered algorithm (importing ``ALGORITHM_MODULES`` first)."""
    from hydra.core.config_store import ConfigStore

    from tb3nav.envs.nav_env import NavEnvConfig

    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    cs.store(group="env", name="nav_env_schema", node=NavEnvConfig)
    cs.store(group="logger", name="logger_schema", node=LoggerConfig)
    import_algorithm_modules()
    for name, schema in ALGO_SCHEMAS.items():
        _store_algo_schema(name, schema)


def resolve_callable(path: str, field_name: str = "algo.builder") -> Callable:
    """``"package.module:function"`` -> the function; a malformed or missing path is a ValueError naming the field."""
    if not isinstance(path, str) or path.count(":") != 1:
        raise ValueError(f"{field_name}={path!r} must be 'package.module:function'")
    module_name, attr = path.split(":")
    module = importlib.import_module(module_name)
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"{field_name}={path!r}: module {module_name!r} has no attribute {attr!r}") from None


def apply_algo_preset(cfg: DictConfig) -> DictConfig:
    """Merge ``cfg.algo.presets[cfg.train.algo_preset]`` into ``cfg.algo`` (in place; returns ``cfg``).

    An unknown preset name is a ValueError listing the presets; a preset naming a field the algorithm schema does
    not have is an error naming that field (the schema is struct).
    """
    preset = cfg.train.algo_preset
    if preset is None:
        return cfg
    presets = cfg.algo.get("presets") or {}
    if preset not in presets:
        raise ValueError(
            f"train.algo_preset={preset!r} is not a preset of algo {cfg.algo.name!r}; choices: {sorted(presets)}"
        )
    overrides = OmegaConf.to_container(presets[preset], resolve=False)
    try:
        cfg.algo = OmegaConf.merge(cfg.algo, overrides)
    except Exception as error:  # omegaconf's errors name the key; add which preset it came from
        raise ValueError(f"algo.presets.{preset} of algo {cfg.algo.name!r} does not fit its schema: {error}") from error
    return cfg


def _positive(cfg: DictConfig, key: str, allow_zero: bool = False) -> None:
    value = OmegaConf.select(cfg, key)
    low = 0 if allow_zero else 1
    if not isinstance(value, int) or value < low:
        raise ValueError(f"{key}={value!r} must be an integer >= {low}")


def validate_config(cfg: DictConfig) -> None:
    """Check the platform's own values (types are checked by the schemas); ValueError naming the field."""
    for key in ("train.total_env_steps", "train.frames_per_batch", "train.eval_episodes", "logger.log_every"):
        _positive(cfg, key)
    for key in ("train.eval_every", "train.checkpoint_every", "train.threads"):
        _positive(cfg, key, allow_zero=True)
    if cfg.train.eval_num_robots is not None:
        _positive(cfg, "train.eval_num_robots")
    device = cfg.train.device
    if not (device in ("cpu", "cuda", "auto") or device.startswith("cuda:")):
        raise ValueError(f"train.device={device!r} must be one of 'cpu', 'cuda', 'cuda:<index>', 'auto'")
    modes = ("offline", "online", "disabled")
    if cfg.logger.wandb_mode not in modes:
        raise ValueError(f"logger.wandb_mode={cfg.logger.wandb_mode!r} must be one of {list(modes)}")
    for key in ("name", "builder"):
        if OmegaConf.is_missing(cfg.algo, key):
            raise ValueError(f"algo.{key} is missing: every conf/algo/*.yaml sets name and builder")


#: Keys that may change between a run and its resumption without invalidating the checkpoint.
HASH_EXCLUDED_KEYS: tuple[str, ...] = (
    "train.total_env_steps",
    "train.resume",
    "train.device",
    "train.threads",
    "train.eval_gif",
    "train.eval_gif_frames",
    "logger",
    "runs_root",
    "run_name",
    "run_dir",
)


def config_hash(resolved: dict) -> str:
    """A short hash of the resolved config, without :data:`HASH_EXCLUDED_KEYS` (a resumed run must match it)."""
    relevant = json.loads(json.dumps(resolved, default=str))
    for dotted in HASH_EXCLUDED_KEYS:
        node = relevant
        *parents, last = dotted.split(".")
        for part in parents:
            node = node.get(part, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    text = json.dumps(relevant, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def schema_defaults(algo_name: str) -> dict:
    """The schema default of every ``env``, ``train``, ``logger`` and ``algo`` field of a run of ``algo_name`` (its
    registered schema; no algo part if it has none), and of the root's own fields (``seed``, ``runs_root``, ...), as a
    nested dict of plain values. A field added to a schema after a checkpoint was written is absent from that
    checkpoint's config; its default is what the older code did, which is how
    :func:`tb3nav.platform.checkpoint.check_compatible` lets such a run resume. Interpolated defaults (``run_dir``)
    are left out: their resolved value is not the schema's string, so such a field, if new, still blocks a resume."""
    from tb3nav.envs.nav_env import NavEnvConfig

    tree: dict[str, Any] = {"env": asdict(NavEnvConfig()), "train": asdict(TrainConfig()),
                            "logger": asdict(LoggerConfig())}
    for spec in fields(RunConfig):
        if spec.name not in tree and spec.default is not MISSING_DEFAULT and spec.default != MISSING \
                and not (isinstance(spec.default, str) and "${" in spec.default):
            tree[spec.name] = spec.default
    schema = ALGO_SCHEMAS.get(algo_name)
    if schema is not None:
        tree["algo"] = asdict(schema())
    return json.loads(json.dumps(tree, default=str))
