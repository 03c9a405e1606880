"""The best evaluation's policy, published beside the final one.

A run's ``policy.pt`` holds its last networks, those its final ``eval.json`` evaluated. The DreamerV3 row of the
study's table gives the best of a run's evaluations (the study's rule), and a run can peak before its budget ends
(a DreamerV3 run on stage 3 at 99 % at 75k env steps and 55 % at 100k). So where a run's best periodic evaluation
beats its final one, its results folder also gets:

- ``best_policy.pt``: the small policy file (:func:`~tb3nav.platform.policy.save_policy`) of the run's ``best.pt``,
  which the loop writes at each new best periodic evaluation;
- ``best_eval.json``: that evaluation's summary (its per-episode rows stay in the run's ``eval/``).

``tb3nav-evaluate checkpoint=<folder>/best_policy.pt`` plays the same episodes as the periodic evaluation (the
training seed plus the evaluation offset) and reproduces ``best_eval.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from tb3nav.platform.metrics import read_jsonl
from tb3nav.platform.policy import save_policy

__all__ = ["BEST_POLICY", "BEST_EVAL", "best_evaluation", "evaluation_rates", "publish_best_policy",
           "write_best_policy"]

BEST_POLICY, BEST_EVAL = "best_policy.pt", "best_eval.json"


def evaluation_rates(folder: str | Path) -> list[float]:
    """The success rates of a run or results folder's evaluations, in order (its ``metrics.jsonl`` rows)."""
    path = Path(folder) / "metrics.jsonl"
    rows = read_jsonl(path) if path.is_file() else []
    return [row["eval/success_rate"] for row in rows if "eval/success_rate" in row]


def best_evaluation(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's best periodic evaluation (the first of the highest, as the loop keeps ``best.pt``), without its
    per-episode rows; ``None`` when the run has none."""
    best = None
    for path in sorted((Path(run_dir) / "eval").glob("step*.json")):
        summary = json.loads(path.read_text())
        if best is None or summary["success_rate"] > best["success_rate"]:
            best = summary
    if best is not None:
        best.pop("per_episode", None)
    return best


def publish_best_policy(run_dir: str | Path, folder: str | Path) -> Path | None:
    """Write ``best_policy.pt`` and ``best_eval.json`` into the results ``folder`` of ``run_dir`` where the run's
    best periodic evaluation beats its final one; returns the policy's path, or ``None`` (and removes an older
    pair, e.g. of a run since trained on to a better end) where the final policy is the best."""
    run_dir, folder = Path(run_dir), Path(folder)
    best, final = best_evaluation(run_dir), json.loads((run_dir / "eval.json").read_text())
    if best is None or best["success_rate"] <= final["success_rate"] or not (run_dir / "best.pt").is_file():
        for name in (BEST_POLICY, BEST_EVAL):
            (folder / name).unlink(missing_ok=True)
        return None
    return write_best_policy(run_dir, folder, best)


def write_best_policy(run_dir: Path, folder: Path, best: dict[str, Any]) -> Path:
    """``best_policy.pt`` from ``run_dir/best.pt`` and ``best_eval.json`` from ``best``, checked to be of the same
    env step (a ``best.pt`` of another evaluation is refused with ``ValueError``, and nothing is left behind)."""
    policy = save_policy(run_dir / "best.pt", folder / BEST_POLICY)
    steps = int(torch.load(policy, map_location="cpu", weights_only=False)["source"]["env_steps"])
    if steps != best["env_steps"]:
        policy.unlink()
        raise ValueError(f"{run_dir / 'best.pt'} is of env step {steps}, its best evaluation of {best['env_steps']}")
    record = {**best, "policy": BEST_POLICY, "source": str(run_dir / "best.pt")}
    (folder / BEST_EVAL).write_text(json.dumps(record, indent=1))
    return policy
