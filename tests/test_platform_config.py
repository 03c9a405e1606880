"""The config tree: composes for every group option, typed schemas, clear errors naming fields and choices."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf

from conftest import LINEAR_STEERING_CFG, compose_config
from tb3nav.platform.config import (
    ALGO_SCHEMAS,
    ConfigError,
    LoggerConfig,
    TrainConfig,
    apply_algo_preset,
    command_line_keys,
    as_schema,
    config_hash,
    resolve_callable,
    schema_defaults,
    validate_run,
)

CONF = Path(__file__).resolve().parents[1] / "conf"


@pytest.mark.parametrize("stage", [p.stem for p in sorted((CONF / "env").glob("stage*.yaml"))])
def test_every_stage_file_sets_its_stage(stage):
    cfg = compose_config([f"env={stage}"])
    assert f"stage{cfg.env.stage}" == stage
    assert OmegaConf.get_type(cfg.env).__name__ == "NavEnvConfig"


def test_debug_experiment_shrinks_and_selects_the_debug_preset():
    cfg = compose_config(["experiment=debug"])
    assert cfg.train.algo_preset == "debug" and cfg.train.total_env_steps <= 1024
    assert cfg.env.num_robots <= 8 and cfg.train.eval_episodes <= 8
    assert cfg.run_dir.startswith("runs/debug/")


def test_paper_experiment_sets_the_study_codes_speeds():
    cfg = compose_config(["experiment=paper"])
    assert (cfg.env.max_linear_velocity, cfg.env.max_angular_velocity) == (0.1, 0.2)


def test_run_dir_names_algo_stage_beams_seed():
    cfg = compose_config(["algo=sac", "env=stage3", "env.beams=360", "seed=7"])
    assert cfg.run_dir == "runs/sac/stage3-beams360-seed7"


def test_unknown_algo_or_env_lists_the_choices():
    with pytest.raises(MissingConfigException) as error:
        compose_config(["algo=nope"])
    assert "sac" in str(error.value) and "nope" in str(error.value)
    with pytest.raises(MissingConfigException) as error:
        compose_config(["env=stage9"])
    assert "stage1" in str(error.value)


def test_wrong_field_or_type_names_the_field():
    with pytest.raises(ConfigCompositionException) as error:
        compose_config(["env.bemas=10"])
    assert "bemas" in repr(error.value.__cause__) or "bemas" in str(error.value)
    with pytest.raises(ConfigCompositionException) as error:
        compose_config(["train.total_env_steps=many"])
    assert "total_env_steps" in str(error.value.__cause__)
    with pytest.raises(ConfigCompositionException):
        compose_config(["algo=sac", "algo.no_such_field=1"])


@pytest.mark.parametrize(
    "override, field",
    [
        ("train.device=tpu", "train.device"),
        ("train.frames_per_batch=0", "train.frames_per_batch"),
        ("train.eval_episodes=0", "train.eval_episodes"),
        ("logger.wandb_mode=sometimes", "logger.wandb_mode"),
        ("train.checkpoint_every=-1", "train.checkpoint_every"),
    ],
)
def test_bad_values_are_config_errors_naming_the_field(override, field):
    cfg = compose_config([override], algo=LINEAR_STEERING_CFG)
    with pytest.raises(ConfigError, match="^" + field.replace(".", r"\.") + ": .* is not allowed; "):
        validate_run(cfg)


def test_algo_preset_merges_and_unknown_preset_lists_choices():
    cfg = compose_config(["train.algo_preset=debug"], algo=LINEAR_STEERING_CFG)
    assert apply_algo_preset(cfg).algo.batch_size == LINEAR_STEERING_CFG["presets"]["debug"]["batch_size"]
    cfg = compose_config(["train.algo_preset=huge"], algo=LINEAR_STEERING_CFG)
    with pytest.raises(ConfigError, match=r"train.algo_preset: 'huge' is not allowed; .* are debug"):
        apply_algo_preset(cfg)


def test_the_command_line_wins_over_the_algo_preset():
    overrides = ["algo=sac", "experiment=debug", "algo.batch_size=7"]
    assert apply_algo_preset(compose_config(overrides), overrides).algo.batch_size == 7
    preset = apply_algo_preset(compose_config(overrides), []).algo.batch_size  # without the command line
    assert preset == compose_config(["algo=sac"]).algo.presets.debug.batch_size != 7
    assert command_line_keys(["algo=sac", "+algo.x=1", "~algo.y", "seed=0,1"]) == ["algo", "algo.x", "seed"]


def test_builder_path_errors_name_the_field():
    with pytest.raises(ValueError, match="algo.builder"):
        resolve_callable("no_colon_here")
    with pytest.raises(ValueError, match="has no attribute 'nothing'"):
        resolve_callable("tb3nav.platform.config:nothing")


def test_one_converter_takes_a_dictconfig_a_mapping_or_the_dataclass_and_validates():
    train = as_schema({"total_env_steps": 7}, TrainConfig, "train")
    assert isinstance(train, TrainConfig) and train.total_env_steps == 7 and train.frames_per_batch == 64
    assert as_schema(OmegaConf.create({"wandb": False}), LoggerConfig).wandb is False
    assert as_schema(TrainConfig(threads=1), TrainConfig).threads == 1
    with pytest.raises(ConfigError, match=r"^train\.total_env_steps: -1 is not allowed; it must be an integer >= 1$"):
        as_schema(TrainConfig(total_env_steps=-1), TrainConfig)
    with pytest.raises(ConfigError, match=r"^train\.no_such: unknown train field; the fields of TrainConfig are "):
        as_schema({"no_such": 1}, TrainConfig, "train")
    with pytest.raises(ConfigError, match=r"^train\.threads: .*; see TrainConfig"):
        as_schema({"threads": "many"}, TrainConfig, "train")


@pytest.mark.parametrize("override, message", [
    ("env.stage=7", "env.stage: unknown stage '7'; known stages are 1, 2, 3, 4, 5, 6"),
    ("env.beams=-3", "env.beams: -3 is not one of 10, 360"),
    ("train.total_env_steps=-1", "train.total_env_steps: -1 is not allowed; it must be an integer >= 1"),
    ("algo.tau=0", "algo.tau: 0.0 is not allowed; it must be in (0, 1]"),
])
def test_validate_run_checks_every_section_with_its_schema(override, message):
    with pytest.raises(ConfigError) as error:
        validate_run(compose_config(["algo=td3", override]))
    assert str(error.value) == message


def test_every_algo_schema_is_registered_explicitly_and_the_yaml_holds_only_differences():
    from dataclasses import asdict

    assert set(ALGO_SCHEMAS) == {"sac", "td3", "ddpg", "dreamerv3"}
    for path in sorted((CONF / "algo").glob("*.yaml")):
        raw = OmegaConf.to_container(OmegaConf.load(path))
        schema = ALGO_SCHEMAS.get(path.stem)
        if schema is None:  # a file extending another algorithm's file (dreamerv3_small): differs from that file
            continue
        defaults = asdict(schema())
        same = [key for key, value in raw.items() if key != "defaults" and defaults.get(key) == value]
        assert same == [], f"{path.name} repeats schema defaults {same}"
    assert compose_config(["algo=ddpg"]).algo.exploration.kind == "ou"


def test_config_hash_ignores_budget_and_logging_but_not_hyperparameters():
    base = OmegaConf.to_container(compose_config([], algo=LINEAR_STEERING_CFG), resolve=True)
    longer = OmegaConf.to_container(
        compose_config(["train.total_env_steps=7", "logger=files", "run_dir=elsewhere"], algo=LINEAR_STEERING_CFG),
        resolve=True,
    )
    other = OmegaConf.to_container(compose_config(["env.beams=360"], algo=LINEAR_STEERING_CFG), resolve=True)
    assert config_hash(base) == config_hash(longer) != config_hash(other)


def test_a_checkpoint_older_than_a_new_field_resumes_only_at_its_default():
    """A field added to a schema after a checkpoint was written (here env.beam_layout) is absent from its config: at
    its default the run resumes (that is what the older code did); at any other value, or with another change, not."""
    import copy

    from tb3nav.platform.checkpoint import CheckpointError, check_compatible

    now = OmegaConf.to_container(compose_config([], algo=LINEAR_STEERING_CFG), resolve=True)
    old = copy.deepcopy(now)
    del old["env"]["beam_layout"]
    state = {"algo_name": now["algo"]["name"], "config_hash": config_hash(old), "config": old}
    defaults = schema_defaults(now["algo"]["name"])
    assert defaults["env"]["beam_layout"] == "uniform" and defaults["train"]["resume"] is True

    def check(cfg, **kw):
        return check_compatible(state, algo_name=cfg["algo"]["name"], config_hash=config_hash(cfg), config=cfg,
                                path="last.pt", **kw)

    assert check(now, defaults=defaults) == ["env.beam_layout"]
    assert check(old, defaults=defaults) == []  # the same config: nothing to explain
    with pytest.raises(CheckpointError, match="env.beam_layout"):
        check(now)  # without the schema defaults every difference counts
    fused = copy.deepcopy(now)
    fused["env"]["beam_layout"] = "paper"
    with pytest.raises(CheckpointError, match=r"env.beam_layout: '<absent>' vs 'paper'"):
        check(fused, defaults=defaults)
    wider = copy.deepcopy(now)
    wider["env"]["beams"] = 360
    with pytest.raises(CheckpointError, match="env.beams"):
        check(wider, defaults=defaults)

    # a field of the root itself (next to seed) is covered the same way
    assert defaults["seed"] == 0 and defaults["runs_root"] == "runs" and "run_dir" not in defaults
    rootless = copy.deepcopy(now)
    del rootless["seed"]
    state.update(config_hash=config_hash(rootless), config=rootless)
    assert check(now, defaults=defaults) == ["seed"]
    reseeded = copy.deepcopy(now)
    reseeded["seed"] = 3
    with pytest.raises(CheckpointError, match="seed"):
        check(reseeded, defaults=defaults)
