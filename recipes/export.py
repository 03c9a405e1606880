"""Export a trained policy with its observation pipeline: ONNX and/or TorchScript, and a JSON manifest.

    python -m tb3nav.recipes.export checkpoint=runs/td3/stage1-beams10-seed0/best.pt format=both
    tb3nav-export checkpoint=results/dreamerv3/stage1-beams360-seed0 format=onnx out=exported/dreamerv3-s1-b360

``checkpoint`` is a training checkpoint (``last.pt``, ``best.pt``), a small policy file (``policy.pt``), or a run or
results folder holding one of them (``policy.pt`` first, then ``best.pt``, then ``last.pt``). ``out`` is the path
stem of the files (default: ``<checkpoint dir>/exported/policy``): ``<out>.onnx``, ``<out>.ts``, ``<out>.json``.

After writing, the recipe drives the trained env for ``parity_steps`` robot-steps with the eager policy and records
in the manifest the largest action difference of each file on them (``parity``). Prints the manifest's summary as
JSON. Inputs, outputs and the recurrent state are described in :mod:`tb3nav.platform.deploy`.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides

__all__ = ["ExportConfig", "export", "main"]

FORMAT_CHOICES = {"onnx": ("onnx",), "torchscript": ("torchscript",), "both": ("onnx", "torchscript")}


@dataclass
class ExportConfig:
    """Options of ``tb3nav-export``.

    Attributes:
        checkpoint: a ``last.pt`` / ``best.pt`` / ``policy.pt``, or a run or results folder holding one.
        format: ``onnx``, ``torchscript`` or ``both``.
        out: path stem of the written files (``None``: ``<checkpoint dir>/exported/policy``).
        parity_steps: robot-steps of the trained env on which each file is compared with the eager policy
            (0: no check).
        parity_robots: robots of that env.
        seed: the env seed of the parity check.
    """

    checkpoint: str = MISSING
    format: str = "both"
    out: Optional[str] = None
    parity_steps: int = 1000
    parity_robots: int = 4
    seed: int = 0


ConfigStore.instance().store(name="export_schema", node=ExportConfig)
# No run directory, no log file: the outputs go where ``out`` says (as tb3nav-evaluate).
ConfigStore.instance().store(name="export", node={
    "defaults": ["export_schema", {"override hydra/job_logging": "stdout"}, {"override hydra/hydra_logging": "none"},
                 "_self_"],
    "hydra": {"run": {"dir": "."}, "output_subdir": None, "job": {"chdir": False}},
})


def _validate(cfg: DictConfig) -> None:
    if cfg.format not in FORMAT_CHOICES:
        raise ValueError(f"format: {cfg.format!r} is not one of {', '.join(map(repr, FORMAT_CHOICES))}")
    for name in ("parity_steps", "parity_robots"):
        if int(cfg[name]) < (0 if name == "parity_steps" else 1):
            raise ValueError(f"{name}: must be {'>= 0' if name == 'parity_steps' else '>= 1'}, got {cfg[name]}")


def export(cfg: DictConfig) -> dict:
    """Run the export of ``cfg`` (an :class:`ExportConfig`); returns the summary the CLI prints."""
    _validate(cfg)  # before the heavy imports: a bad option fails at once
    from tb3nav.platform.deploy import deployable_policy
    from tb3nav.platform.exported import ExportedPolicy, action_differences, export_files, manifest_of, record_steps
    from tb3nav.platform.policy import file_sha256, find_policy_source, restore_policy
    from tb3nav.platform.provenance import code_state

    source = find_policy_source(cfg.checkpoint)
    restored = restore_policy(source, num_robots=cfg.parity_robots, seed=cfg.seed)
    try:
        module = deployable_policy(restored.env, restored.algo.eval_policy)
        sha = file_sha256(source)
        origin = restored.metadata.get("source") or {}
        metadata = {"code": code_state(),
                    "source": {"path": str(source), "sha256": sha, "training_checkpoint": origin or None}}
        config = OmegaConf.to_container(restored.cfg, resolve=True)
        manifest = manifest_of(module, config, restored.env, metadata)
        out = Path(cfg.out) if cfg.out is not None else source.parent / "exported" / "policy"
        files = export_files(module, out, FORMAT_CHOICES[cfg.format], manifest)
        parity = {}
        if cfg.parity_steps:
            recorded = record_steps(restored.env, restored.algo.eval_policy, module, cfg.parity_steps, cfg.seed)
            parity = {"steps": cfg.parity_steps, "eager_wrapper": action_differences(recorded, module)}
            for name in FORMAT_CHOICES[cfg.format]:
                parity[name] = action_differences(recorded, ExportedPolicy(files[name]))
            manifest_path = files["manifest"]
            record = json.loads(manifest_path.read_text())
            record["parity"] = parity
            manifest_path.write_text(json.dumps(record, indent=1))
    finally:
        restored.env.close()
    return {"algo": manifest["algo"], "files": {k: str(v) for k, v in files.items()}, "parity": parity,
            "source_sha256": sha}


@hydra.main(version_base="1.3", config_path=None, config_name="export")
def _export(cfg: DictConfig) -> None:
    try:
        summary = export(cfg)
    except (ValueError, FileNotFoundError, PermissionError) as error:  # CheckpointError is a ValueError
        if os.environ.get("TB3NAV_DEBUG") == "1":
            raise
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(summary, indent=1))


def main() -> None:
    """Console entry point (``tb3nav-export``)."""
    check_overrides("export", config_module=None)
    _export()


if __name__ == "__main__":
    main()
