"""Results: export a finished run to ``results/<algo>/stage<k>-beams<b>-seed<s>/`` and tabulate all of them.

An exported folder holds ``metrics.jsonl`` (the whole run), ``eval.json`` (the final evaluation: ``success_rate``,
``episodes``, ``env_steps``, ``wall_clock_s``, ``command``, plus ``env_steps_to_target`` / ``wall_clock_s_to_target``:
the first periodic evaluation at or above the target success rate), ``eval.csv`` (per episode), ``config.yaml``
and ``curve.png`` (success rate against env steps).

Example::

    folder = export_run("runs/sac/stage1-beams10-seed0", "results")
    print(results_table("results"))
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import yaml

from tb3nav.platform.metrics import STEP_KEY, read_jsonl

__all__ = ["export_run", "plot_success_curve", "results_table", "first_reaching", "TARGET_SUCCESS"]

#: Issue 3 / 4 target: at least 95 % success on 100 evaluation episodes.
TARGET_SUCCESS = 0.95


def first_reaching(rows: list[dict[str, Any]], target: float = TARGET_SUCCESS) -> dict[str, Any] | None:
    """The first evaluation row whose ``eval/success_rate`` is at least ``target`` (``None`` if none)."""
    for row in rows:
        if row.get("eval/success_rate", -1.0) >= target:
            return row
    return None


def plot_success_curve(rows: list[dict[str, Any]], path: str | os.PathLike, title: str = "") -> Path:
    """Evaluation success rate (markers) and the training episodes' success rate (line) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [(r[STEP_KEY], r["train/success_rate"]) for r in rows if "train/success_rate" in r]
    evals = [(r[STEP_KEY], r["eval/success_rate"]) for r in rows if "eval/success_rate" in r]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    if train:
        ax.plot(*zip(*train), color="tab:blue", alpha=0.4, lw=1, label="training episodes")
    if evals:
        ax.plot(*zip(*evals), "o-", color="tab:blue", ms=3, label="evaluation (deterministic)")
    ax.axhline(TARGET_SUCCESS, color="grey", ls="--", lw=0.8, label=f"{TARGET_SUCCESS:.0%} target")
    ax.set(xlabel="env steps", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def export_run(run_dir: str | os.PathLike, results_root: str | os.PathLike = "results") -> Path:
    """Copy a finished run's artefacts to ``<results_root>/<algo>/stage<k>-beams<b>-seed<s>/``; returns it."""
    run_dir = Path(run_dir)
    config_path, eval_path = run_dir / "config.yaml", run_dir / "eval.json"
    for path in (config_path, eval_path, run_dir / "metrics.jsonl"):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not a finished run (train with train.final_eval=true)")
    config = yaml.safe_load(config_path.read_text())
    name = f"stage{config['env']['stage']}-beams{config['env']['beams']}-seed{config['seed']}"
    out = Path(results_root) / config["algo"]["name"] / name
    out.mkdir(parents=True, exist_ok=True)
    rows = read_jsonl(run_dir / "metrics.jsonl")
    summary = json.loads(eval_path.read_text())
    summary.pop("per_episode", None)  # per-episode rows are in eval.csv
    reached = first_reaching(rows)
    summary["target_success_rate"] = TARGET_SUCCESS
    summary["env_steps_to_target"] = reached[STEP_KEY] if reached else None
    summary["train_rows"] = sum(1 for r in rows if "train/episodes" in r)
    throughput = [r for r in rows if "time/env_steps_per_s" in r]
    if throughput:
        summary["env_steps_per_s"] = sum(r["time/env_steps_per_s"] for r in throughput) / len(throughput)
        rates = [r["time/updates_per_s"] for r in throughput if "time/updates_per_s" in r]
        summary["updates_per_s"] = sum(rates) / len(rates) if rates else None
    (out / "eval.json").write_text(json.dumps(summary, indent=1))
    for name_ in ("metrics.jsonl", "eval.csv", "config.yaml"):
        if (run_dir / name_).is_file():
            shutil.copyfile(run_dir / name_, out / name_)
    plot_success_curve(rows, out / "curve.png", title=f"{config['algo']['name']} {name}")
    return out


def results_table(results_root: str | os.PathLike = "results") -> str:
    """A markdown table of every ``<results_root>/<algo>/<run>/eval.json``."""
    lines = [
        "| algo | run | success | collision | timeout | mean steps (success) | env steps | wall clock (s) "
        "| env steps to 95 % |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for path in sorted(Path(results_root).glob("*/*/eval.json")):
        s = json.loads(path.read_text())
        fmt = lambda v, spec: "–" if v is None else format(v, spec)  # noqa: E731
        lines.append(
            f"| {path.parent.parent.name} | {path.parent.name} | {s['success_rate']:.2f} | {s['collision_rate']:.2f} "
            f"| {s['timeout_rate']:.2f} | {fmt(s.get('mean_steps_success'), '.1f')} | {s['env_steps']} "
            f"| {fmt(s.get('wall_clock_s'), '.0f')} | {fmt(s.get('env_steps_to_target'), 'd')} |"
        )
    return "\n".join(lines)
