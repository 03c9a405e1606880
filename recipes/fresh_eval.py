"""The picked policy of a results folder on fresh episodes: how much of a best-of-evaluations figure is selection.

The study's DreamerV3 figure is the best of a run's periodic evaluations, and every periodic evaluation plays the
same episodes (the training seed + ``EVAL_SEED_OFFSET``): the best of ~20 noisy figures on one episode set is the
highest of them by construction. This recipe plays the policy that the best-of rule picks (``best_policy.pt`` where
the best evaluation beats the final one, else ``policy.pt``; none for a folder exported before ``best_policy.pt``
was, whose best evaluation beats its final one) on episodes of another seed, the training seed +
:data:`FRESH_SEED_OFFSET`, and writes ``fresh_eval.json`` / ``fresh_eval.csv`` beside it: an estimate of that
policy's success that no selection has seen.

The report (``tb3nav-report``) writes it for every folder of a best-of cell where it is missing or of another policy
(the sha256 it names), and its paragraphs give the mean beside the best-of figure. By hand, for one folder::

    tb3nav-evaluate checkpoint=<folder>/best_policy.pt seed=<training seed + 2000006>
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from tb3nav.platform.files import atomic_write_text, file_sha256
from tb3nav.platform.loop import EVAL_SEED_OFFSET
from tb3nav.platform.policy import POLICY_NAME, evaluate_checkpoint
from tb3nav.recipes.best_policy import BEST_POLICY, evaluation_rates

__all__ = ["FRESH_EVAL", "FRESH_SEED_OFFSET", "fresh_evaluation", "fresh_success", "picked_policy"]

#: ``fresh_eval.json`` and ``fresh_eval.csv`` in the results folder.
FRESH_EVAL = "fresh_eval"
#: Fresh episodes: a seed that neither the training env (the seed) nor the periodic evaluations (the seed +
#: ``EVAL_SEED_OFFSET``) used.
FRESH_SEED_OFFSET = 2 * EVAL_SEED_OFFSET


def picked_policy(folder: str | Path) -> Path | None:
    """The policy that the best-of-evaluations rule picks: the folder's ``best_policy.pt`` (published where the
    best periodic evaluation beats the final one, :mod:`tb3nav.recipes.best_policy`), else its ``policy.pt`` where
    the final evaluation is the best; ``None`` where the best one's networks were not kept (a folder exported before
    ``best_policy.pt`` was) or there is no policy."""
    folder = Path(folder)
    if (folder / BEST_POLICY).is_file():
        return folder / BEST_POLICY
    final = json.loads((folder / "eval.json").read_text())["success_rate"]
    if not (folder / POLICY_NAME).is_file() or max(evaluation_rates(folder), default=final) > final:
        return None
    return folder / POLICY_NAME


def fresh_evaluation(folder: str | Path, episodes: int = 100) -> dict[str, Any]:
    """Play the folder's :func:`picked_policy` on ``episodes`` fresh episodes; writes and returns the summary, with
    the policy's file name and sha256 (which policy it describes)."""
    folder = Path(folder)
    policy = picked_policy(folder)
    if policy is None:
        raise ValueError(f"{folder}: no picked policy (best_policy.pt, or policy.pt where the final evaluation is the "
                         "best)")
    seed = int(yaml.safe_load((folder / "config.yaml").read_text())["seed"]) + FRESH_SEED_OFFSET
    summary = evaluate_checkpoint(policy, episodes=episodes, seed=seed, out=folder / FRESH_EVAL)
    record = json.loads(Path(summary["json"]).read_text())
    record.update(checkpoint=policy.name, policy_sha256=file_sha256(policy))  # a path relative to the folder
    atomic_write_text(Path(summary["json"]), json.dumps(record, indent=1) + "\n")
    return {**summary, "checkpoint": policy.name, "policy_sha256": record["policy_sha256"]}


def fresh_success(folder: str | Path) -> float | None:
    """The success rate of the folder's fresh evaluation, or ``None`` where it has none of its present picked
    policy (none written yet, or the policy changed since)."""
    folder = Path(folder)
    path, policy = folder / f"{FRESH_EVAL}.json", picked_policy(folder)
    if policy is None or not path.is_file():
        return None
    record = json.loads(path.read_text())
    current = record.get("checkpoint") == policy.name and record.get("policy_sha256") == file_sha256(policy)
    return float(record["success_rate"]) if current else None

