"""The exported files the docs publish (docs/deploy.md): ONNX, TorchScript and manifest of a few results folders'
``policy.pt`` under ``<folder>/exported/``, with the ONNX file's own 100-episode evaluation beside them.

A results folder's policy changes whenever its cell is trained again; its published files are then of the old
networks (their manifest names the old ``policy.pt``'s sha256). The report exports such a folder again::

    <folder>/exported/policy.onnx, policy.ts, policy.json      tb3nav-export checkpoint=<folder> format=both
    <folder>/exported/evaluate_policy.json, .csv               tb3nav-evaluate checkpoint=<folder>/exported/policy.onnx
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Sequence

from omegaconf import OmegaConf

from tb3nav.platform.evaluation import write_evaluation
from tb3nav.platform.exported import evaluate_exported
from tb3nav.platform.policy import POLICY_NAME, file_sha256
from tb3nav.recipes.export import ExportConfig, export

__all__ = ["PUBLISHED", "export_is_current", "publish_exports"]

#: The results folders (under the results root) whose exports docs/deploy.md and the README use.
PUBLISHED = ("td3/stage1-beams10-seed0", "dreamerv3_small/stage1-beams360-seed0")


def export_is_current(folder: Path) -> bool:
    """Whether ``folder/exported/`` holds the export of the folder's present ``policy.pt`` and its evaluation."""
    manifest, evaluation = folder / "exported" / "policy.json", folder / "exported" / "evaluate_policy.json"
    if not manifest.is_file() or not evaluation.is_file():
        return False
    return json.loads(manifest.read_text())["source"]["sha256"] == file_sha256(folder / POLICY_NAME)


def publish_exports(results_root: str | Path, folders: Sequence[str] = PUBLISHED, episodes: int = 100) -> list[Path]:
    """Export again (both formats) and evaluate the ONNX file of every folder of ``folders`` whose published files are
    not of its present policy; returns the folders exported. A folder without a ``policy.pt`` is skipped."""
    done = []
    for name in folders:
        folder = Path(results_root) / name
        if not (folder / POLICY_NAME).is_file() or export_is_current(folder):
            continue
        shutil.rmtree(folder / "exported", ignore_errors=True)
        export(OmegaConf.structured(ExportConfig(checkpoint=str(folder / POLICY_NAME), format="both")))
        onnx = folder / "exported" / "policy.onnx"
        write_evaluation(evaluate_exported(onnx, episodes=episodes), onnx, None, {"checkpoint": str(onnx)})
        done.append(folder)
    return done
