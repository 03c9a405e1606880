"""Typed schemas of the Hydra config tree (``conf/``), the one converter to them, and the algorithm schema table.

The tree has four groups and a few root keys::

    env/         NavEnvConfig (tb3nav.envs.nav_env), one file per stage: stage1.yaml ... stage6.yaml
    algo/        one AlgoConfig subclass per algorithm, listed in ALGO_SCHEMAS (sac, ddpg, td3, dreamerv3)
    logger/      LoggerConfig: JSONL + CSV always, wandb offline by default
    experiment/  ``# @package _global_`` override files (debug, paper, ...)
    train        TrainConfig: step budget, intervals, evaluation, checkpoints, device, threads
    seed, runs_root, run_name, run_dir

Each schema checks its own values in ``validate()``; :func:`as_schema` turns a DictConfig, a mapping or the
dataclass itself into a validated schema instance, and :func:`validate_run` does so for every section of a
composed run config. The YAML files hold only what differs from their schema's defaults. :func:`register_configs`
puts every schema in Hydra's ``ConfigStore``; the recipes call it before composing.

Example::

    from hydra import compose, initialize_config_module
    from tb3nav.platform.config import register_configs, validate_run

    register_configs()
    with initialize_config_module("tb3nav.conf", version_base="1.3"):
        cfg = validate_run(compose("config", overrides=["algo=sac", "env=stage1", "experiment=debug"]))
"""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Mapping
from dataclasses import MISSING as MISSING_DEFAULT
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any, Callable, Iterator, Optional, Sequence

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from tb3nav.platform.cli import UserError

__all__ = [
    "AlgoConfig",
    "ALGO_SCHEMAS",
    "ConfigError",
    "LoggerConfig",
    "TrainConfig",
    "RunConfig",
    "algo_schema",
    "as_schema",
    "require",
    "register_configs",
    "resolve_callable",
    "apply_algo_preset",
    "command_line_keys",
    "validate_run",
    "config_hash",
    "schema_defaults",
    "HASH_EXCLUDED_KEYS",
]


class ConfigError(UserError, ValueError):
    """A config value that is not allowed. The message reads ``<field>: <problem>; <allowed values or the fix>``."""


def require(ok: bool, name: str, value: Any, allowed: str) -> None:
    """Raise :class:`ConfigError` ``<name>: <value> is not allowed; <allowed>`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{name}: {value!r} is not allowed; {allowed}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def require_int(name: str, value: Any, low: int) -> None:
    """``value`` must be an integer >= ``low``."""
    require(_is_int(value) and value >= low, name, value, f"it must be an integer >= {low}")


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

    def validate(self) -> "LoggerConfig":
        modes = ("offline", "online", "disabled")
        require(self.wandb_mode in modes, "logger.wandb_mode", self.wandb_mode, f"allowed values are {', '.join(modes)}")
        require_int("logger.log_every", self.log_every, 1)
        return self


#: ``train.device`` values besides ``cuda:<index>``.
DEVICES = ("cpu", "cuda", "auto")


@dataclass
class TrainConfig:
    """Budget, intervals, evaluation, checkpoints and hardware of one training run.

    Attributes:
        total_env_steps: env steps to collect (one env step = one robot's transition).
        frames_per_batch: env steps per collected batch; rounded up to a multiple of ``env.num_robots``.
        eval_every: env steps between two periodic evaluations (0: only the final one).
        eval_episodes: completed episodes per evaluation.
        eval_num_robots: robots of the evaluation env (``None``: as ``env.num_robots``).
        final_eval: evaluate once more at the end of training.
        eval_gif: save the first evaluation frames of each evaluation as a GIF (and log it to wandb as video).
        eval_gif_frames: the most frames per GIF.
        checkpoint_every: env steps between two ``last.pt`` checkpoints (0: only at the end).
        checkpoint_replay_buffer: also save the replay buffer (only the rows written so far) with each ``last.pt``,
            so a resumed run continues on the same data and loses nothing. ``false`` saves disk (360 beams: ~3 kB
            per stored transition) at a price: a resumed run then refills the buffer with ``algo.prefill_steps``
            env steps of its current policy before its next update, and the update count continues at the same
            ratio.
        resume: restart from ``<run_dir>/last.pt`` when it exists (the same command resumes a killed run).
            ``False`` with a checkpoint present is an error, never a silent fresh start over old files.
        algo_preset: name of an entry of ``algo.presets`` to merge into ``algo`` (e.g. ``debug``).
        device: ``cpu``, ``cuda``, ``cuda:<k>`` or ``auto`` (cuda when available) for the algorithm.
        threads: torch intra-op threads (the learner alternates with collection, so it may use every core).
        init_from: a fresh run starts from another run's networks: a run directory (its ``last.pt``, the final
            state of a finished run) or a checkpoint file of the same algorithm and shapes. The replay buffer, the
            counters and the RNGs are this run's own. A run directory that already holds a checkpoint resumes it
            instead (so a killed run goes on exactly).
        init_optimizers: with ``init_from``, also take the optimiser state (moments, step counts).
        init_normalizers: with ``init_from``, also take the env transforms' state (an algorithm's observation
            normaliser). Statistics kept inside an algorithm's networks (DreamerV3's return scale) come with them.
        curriculum: stages run one after another by one command (one job of a sweep), each link in its own run
            directory (``env.stage`` set to the link's stage) and started from the previous link's final
            checkpoint (``init_from``); see :mod:`tb3nav.platform.curriculum`. ``null``: one run on ``env.stage``.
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
    init_from: Optional[str] = None
    init_optimizers: bool = False
    init_normalizers: bool = False
    curriculum: Optional[list[str]] = None

    def validate(self) -> "TrainConfig":
        for key in ("total_env_steps", "frames_per_batch", "eval_episodes", "eval_gif_frames"):
            require_int(f"train.{key}", getattr(self, key), 1)
        for key in ("eval_every", "checkpoint_every", "threads"):
            require_int(f"train.{key}", getattr(self, key), 0)
        if self.eval_num_robots is not None:
            require_int("train.eval_num_robots", self.eval_num_robots, 1)
        device = self.device
        require(device in DEVICES or (device.startswith("cuda:") and device[5:].isdigit()), "train.device", device,
                f"allowed values are {', '.join(DEVICES)}, cuda:<index>")
        require(self.init_from is None or self.init_from.strip() != "", "train.init_from", self.init_from,
                "give a run directory or a checkpoint file, or null")
        if self.curriculum is not None:
            require(len(self.curriculum) > 0 and len(set(self.curriculum)) == len(self.curriculum),
                    "train.curriculum", list(self.curriculum), "give distinct stages in order, e.g. [4,5,6], or null")
        return self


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


class _SchemaTable(Mapping):
    """``name -> schema class`` from ``"package.module:Class"`` paths, imported on first use: the algorithm modules
    import this one (for :class:`AlgoConfig`), so this module cannot import them at its top."""

    def __init__(self, paths: dict[str, str]):
        self.paths = paths

    def __getitem__(self, name: str) -> type:
        if name not in self.paths:
            raise KeyError(name)
        return resolve_callable(self.paths[name], f"ALGO_SCHEMAS[{name!r}]")

    def __iter__(self) -> Iterator[str]:
        return iter(self.paths)

    def __len__(self) -> int:
        return len(self.paths)


#: Every algorithm of ``conf/algo/`` and its schema. DDPG is TD3 with options: the same schema, other values.
ALGO_SCHEMAS: Mapping[str, type] = _SchemaTable({
    "sac": "tb3nav.modules.model_free:SACConfig",
    "td3": "tb3nav.modules.model_free:TD3Config",
    "ddpg": "tb3nav.modules.model_free:TD3Config",
    "dreamerv3": "tb3nav.modules.dreamer:DreamerV3Config",
})


def algo_schema(algo_cfg: Mapping[str, Any]) -> type | None:
    """The schema of an algo config: by its name, else the schema whose default builder it uses (a preset file such
    as ``dreamerv3_small.yaml`` extends another algorithm's file); ``None`` for an algorithm outside the table."""
    name = algo_cfg.get("name")
    if name in ALGO_SCHEMAS:
        return ALGO_SCHEMAS[name]
    for schema in ALGO_SCHEMAS.values():
        if schema().builder == algo_cfg.get("builder"):
            return schema
    return None


def register_configs() -> None:
    """Put every schema in Hydra's ConfigStore: ``run_schema``, ``env/nav_env_schema``, ``logger/logger_schema``
    and ``algo/<name>_schema`` for each entry of :data:`ALGO_SCHEMAS`."""
    from hydra.core.config_store import ConfigStore

    from tb3nav.envs.nav_env import NavEnvConfig

    store = ConfigStore.instance()
    store.store(name="run_schema", node=RunConfig)
    store.store(group="env", name="nav_env_schema", node=NavEnvConfig)
    store.store(group="logger", name="logger_schema", node=LoggerConfig)
    for name, schema in ALGO_SCHEMAS.items():
        store.store(group="algo", name=f"{name}_schema", node=schema)


def _first_line(error: Exception) -> str:
    """An omegaconf error's first line names the key and the problem; the rest is a dump of the objects involved."""
    return " ".join(str(error).splitlines()[:1]).strip() or type(error).__name__


def as_schema(cfg: Any, schema: type, section: str = "") -> Any:
    """``cfg`` (a ``schema`` instance, another dataclass, a DictConfig or a mapping) as a validated ``schema``
    instance: merging into the structured schema rejects unknown fields and wrong types, then the schema's own
    ``validate()`` checks the values. Any problem is a :class:`ConfigError` naming the field (``section``, e.g.
    ``algo``, prefixes the name of a field omegaconf rejects)."""
    try:
        if isinstance(cfg, schema):
            typed = cfg
        else:
            if is_dataclass(cfg):
                cfg = OmegaConf.structured(cfg)
            if not isinstance(cfg, (Mapping, DictConfig)):
                raise ConfigError(f"{section or 'config'}: a {type(cfg).__name__} is not allowed; "
                                  f"give a {schema.__name__}, a DictConfig or a mapping")
            typed = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), cfg))
        if hasattr(typed, "validate"):
            typed.validate()
        return typed
    except ConfigError:
        raise
    except ConfigKeyError as error:
        key = getattr(error, "key", None) or getattr(error, "full_key", None)
        known = ", ".join(f.name for f in fields(schema))
        raise ConfigError(f"{section + '.' if section else ''}{key}: unknown {section or 'config'} field; the fields "
                          f"of {schema.__name__} are {known}") from error
    except OmegaConfBaseException as error:
        key = getattr(error, "full_key", None)
        where = f"{section}.{key}" if section and key else (key or section or "config")
        raise ConfigError(f"{where}: {_first_line(error)}; see {schema.__name__} for the fields and types") from error
    except ValueError as error:
        raise ConfigError(_first_line(error)) from error


def resolve_callable(path: str, field_name: str = "algo.builder") -> Callable:
    """``"package.module:function"`` -> the function; a malformed or missing path is a ConfigError naming the
    field."""
    require(isinstance(path, str) and path.count(":") == 1, field_name, path, "it must read 'package.module:function'")
    module_name, attr = path.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name is None or not module_name.startswith(error.name):
            raise  # the module exists but one of its own imports is missing: a broken install, not a config value
        raise ConfigError(f"{field_name}: {path!r} names no importable module {module_name!r}; "
                          "give 'package.module:function'") from None
    require(hasattr(module, attr), field_name, path, f"module {module_name!r} has no attribute {attr!r}")
    return getattr(module, attr)


def command_line_keys(overrides: Sequence[str] | None = None) -> list[str]:
    """The config keys that command-line ``overrides`` set (``algo.batch_size=7`` -> ``algo.batch_size``; deletions
    left out). ``None``: the overrides of the running Hydra job, or none outside one (``compose`` callers pass
    theirs)."""
    if overrides is None:
        from hydra.core.hydra_config import HydraConfig

        overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return [o.key_or_group for o in OverridesParser.create().parse_overrides(list(overrides)) if not o.is_delete()]


def apply_algo_preset(cfg: DictConfig, overrides: Sequence[str] | None = None) -> DictConfig:
    """Merge ``cfg.algo.presets[cfg.train.algo_preset]`` into ``cfg.algo`` (in place; returns ``cfg``), beneath the
    command line: an ``algo.<field>`` that ``overrides`` set (see :func:`command_line_keys`) keeps its value, so
    ``experiment=debug algo.batch_size=7`` trains with batch 7.

    An unknown preset name is a ConfigError listing the presets; a preset naming a field the algorithm schema does
    not have is an error naming that field (the schema is struct).
    """
    preset = cfg.train.algo_preset
    if preset is None:
        return cfg
    presets = cfg.algo.get("presets") or {}
    require(preset in presets, "train.algo_preset", preset,
            f"the presets of algo {cfg.algo.name!r} are {', '.join(sorted(presets)) or 'none'}")
    from_command_line = {key: OmegaConf.select(cfg, key) for key in command_line_keys(overrides)
                         if key.startswith("algo.") and not key.startswith("algo.presets.")}
    preset_values = OmegaConf.to_container(presets[preset], resolve=False)
    try:
        cfg.algo = OmegaConf.merge(cfg.algo, preset_values)
    except OmegaConfBaseException as error:
        raise ConfigError(f"algo.presets.{preset}: {_first_line(error)}; a preset may set only fields of the algo "
                          "schema") from error
    for key, value in from_command_line.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def validate_run(cfg: DictConfig, overrides: Sequence[str] | None = None) -> DictConfig:
    """Apply the algo preset (beneath the command line's ``overrides``, see :func:`apply_algo_preset`), then check every section of a composed run config against its schema (the env's,
    the algorithm's when :data:`ALGO_SCHEMAS` knows it, ``train``, ``logger``) and resolve every interpolation.
    Nothing is built or written; the first problem is a :class:`ConfigError`. Returns ``cfg``."""
    from tb3nav.envs.nav_env import NavEnvConfig

    cfg = apply_algo_preset(cfg, overrides)
    as_schema(cfg.train, TrainConfig, "train")
    as_schema(cfg.logger, LoggerConfig, "logger")
    as_schema(cfg.env, NavEnvConfig, "env")
    schema = algo_schema(cfg.algo)
    if schema is not None:
        as_schema(cfg.algo, schema, "algo")
    for key in ("name", "builder"):
        require(not OmegaConf.is_missing(cfg.algo, key), f"algo.{key}", "???",
                "every conf/algo/*.yaml sets name and builder")
    try:
        OmegaConf.resolve(OmegaConf.create(OmegaConf.to_container(cfg, resolve=False)))
    except OmegaConfBaseException as error:
        raise ConfigError(f"{getattr(error, 'full_key', 'config')}: {_first_line(error)}; fix the interpolation") \
            from error
    return cfg


#: Keys that may change between a run and its resumption without invalidating the checkpoint.
HASH_EXCLUDED_KEYS: tuple[str, ...] = (
    "train.total_env_steps",
    "train.resume",
    "train.init_from",  # where a fresh run started; a resume continues from its own checkpoint (the source may move)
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
