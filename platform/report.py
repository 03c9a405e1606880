"""Results: export a finished run to ``results/<algo>/stage<k>-beams<b>-seed<s>/`` and gather those folders into the
study's cells (one per algorithm, stage and beam count) with bootstrap confidence intervals over seeds.

An exported folder holds ``metrics.jsonl`` (the whole run), ``eval.json`` (the final evaluation plus provenance:
``code_commit``, ``code_dirty``, ``exported_at``), ``eval.csv`` (per episode), ``config.yaml`` and ``curve.png``.

A folder is *stale* when the code that decides its numbers (``envs/``, ``modules/``, ``platform/``) changed since
its recorded commit, when it records no commit, or when it was exported from uncommitted changes there: its
command would not reproduce it on today's code.

Example::

    folder = export_run("runs/sac/stage1-beams10-seed0", "results")
    runs = collect_runs("results")
    cells = build_cells(runs, study)          # study: a StudyConfig (conf/study/paper.yaml)
"""

from __future__ import annotations

import calendar
import dataclasses
import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml

from tb3nav.platform.metrics import STEP_KEY, read_jsonl
from tb3nav.platform.policy import save_policy
from tb3nav.platform.provenance import CODE_PATHS, SOURCE_REPO, code_state, git

__all__ = [
    "export_run",
    "plot_success_curve",
    "first_reaching",
    "stale_reason",
    "RunRecord",
    "read_run",
    "collect_runs",
    "StudyConfig",
    "Cell",
    "build_cells",
    "build_cell",
    "group_runs",
    "newest_per_seed",
    "bootstrap_ci",
    "mean_curve",
    "mean_or_none",
    "REACH_SUCCESS",
    "CODE_PATHS",
]

#: The success rate whose first crossing the report tabulates ("env steps to reach 90 %", issue 18).
REACH_SUCCESS = 0.9
#: The name of a results folder: ``results/<algo>/stage<k>-beams<b>-seed<s>/``.
RUN_FOLDER = re.compile(r"stage(?P<stage>\d+)-beams(?P<beams>\d+)-seed(?P<seed>\d+)")


def first_reaching(rows: list[dict[str, Any]], target: float = REACH_SUCCESS) -> dict[str, Any] | None:
    """The first evaluation row whose ``eval/success_rate`` is at least ``target`` (``None`` if none)."""
    for row in rows:
        if row.get("eval/success_rate", -1.0) >= target:
            return row
    return None


def evaluation_curve(rows: Iterable[Mapping[str, Any]]) -> list[tuple[int, float]]:
    """``(env steps, success rate)`` of every evaluation row (the periodic ones and the final one)."""
    return [(int(r[STEP_KEY]), float(r["eval/success_rate"])) for r in rows if "eval/success_rate" in r]


def plot_success_curve(rows: list[dict[str, Any]], path: str | os.PathLike, title: str = "") -> Path:
    """Evaluation success rate (markers) and the training episodes' success rate (line) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [(r[STEP_KEY], r["train/success_rate"]) for r in rows if "train/success_rate" in r]
    evals = evaluation_curve(rows)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    if train:
        ax.plot(*zip(*train), color="tab:blue", alpha=0.4, lw=1, label="training episodes")
    if evals:
        ax.plot(*zip(*evals), "o-", color="tab:blue", ms=3, label="evaluation (deterministic)")
    ax.axhline(REACH_SUCCESS, color="grey", ls="--", lw=0.8, label=f"{REACH_SUCCESS:.0%}")
    ax.set(xlabel="env steps", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------------- provenance


def stale_reason(commit: str | None, dirty: bool | None, repo: str | os.PathLike) -> str | None:
    """Why a result made at ``commit`` would not be reproduced by ``repo``'s HEAD, or ``None`` if it would."""
    if not commit:
        return "no code commit recorded"
    if dirty:
        return f"made by uncommitted or mid-run changed code in {', '.join(CODE_PATHS)} (at {commit[:7]})"
    diff = git(repo, "diff", "--quiet", commit, "HEAD", "--", *CODE_PATHS)
    if diff.returncode == 0:
        return None
    if diff.returncode == 1:
        return f"{', '.join(CODE_PATHS)} changed since {commit[:7]}"
    return f"commit {commit[:7]} is not in this repository"


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def export_run(run_dir: str | os.PathLike, results_root: str | os.PathLike = "results",
               repo: str | os.PathLike = SOURCE_REPO) -> Path:
    """Copy a finished run's artefacts to ``<results_root>/<algo>/stage<k>-beams<b>-seed<s>/``; returns it.

    The folder's ``eval.json`` records the code commit and dirty flag of ``repo`` (unless the run recorded its own
    ``code_commit``) and the export time, so that the report can tell whether today's code reproduces it; its
    ``policy.pt`` holds the networks needed to act (from the run's ``last.pt``), which ``tb3nav-evaluate`` loads."""
    run_dir = Path(run_dir)
    config_path, eval_path = run_dir / "config.yaml", run_dir / "eval.json"
    for path in (config_path, eval_path, run_dir / "metrics.jsonl"):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not a finished run (train with train.final_eval=true)")
    config = yaml.safe_load(config_path.read_text())
    name = f"stage{config['env']['stage']}-beams{config['env']['beams']}-seed{config['seed']}"
    out = Path(results_root) / config["algo"]["name"] / name
    rows = read_jsonl(run_dir / "metrics.jsonl")
    summary = json.loads(eval_path.read_text())
    summary.pop("per_episode", None)  # per-episode rows are in eval.csv
    reached = first_reaching(rows)
    summary["target_success_rate"] = REACH_SUCCESS
    summary["env_steps_to_target"] = reached[STEP_KEY] if reached else None
    summary["train_rows"] = sum(1 for r in rows if "train/episodes" in r)
    throughput = [r for r in rows if "time/env_steps_per_s" in r]
    if throughput:
        summary["env_steps_per_s"] = sum(r["time/env_steps_per_s"] for r in throughput) / len(throughput)
        rates = [r["time/updates_per_s"] for r in throughput if "time/updates_per_s" in r]
        summary["updates_per_s"] = sum(rates) / len(rates) if rates else None
    if not summary.get("code_commit"):
        summary.update({f"code_{key}": value for key, value in code_state(repo).items()})
    summary["exported_at"] = _utc_now()
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(summary, indent=1))
    for name_ in ("metrics.jsonl", "eval.csv", "config.yaml"):
        if (run_dir / name_).is_file():
            shutil.copyfile(run_dir / name_, out / name_)
    plot_success_curve(rows, out / "curve.png", title=f"{config['algo']['name']} {name}")
    if (run_dir / "last.pt").is_file():  # the final weights, those eval.json evaluated: tb3nav-evaluate reads it
        save_policy(run_dir / "last.pt", out / "policy.pt")
    return out


# ------------------------------------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunRecord:
    """One results folder, as the report reads it.

    Attributes:
        path: the folder.
        preset: the algo config it ran (``config.yaml``'s ``algo.name``: ``sac``, ``dreamerv3_small``, ...).
        stage, beams, seed: the run's env stage, beam count and seed.
        final_success: the final evaluation's success rate (``eval.json``).
        best_success: the best success rate over all of the run's evaluations (periodic and final).
        env_steps: env steps the run collected.
        curve: ``(env steps, success rate)`` of every evaluation.
        steps_to_reach: env steps of the first evaluation at or above :data:`REACH_SUCCESS` (``None``: never).
        commit: the recorded code commit (``None``: none recorded).
        stale: why today's code would not reproduce it (``None``: it would).
        exported_at: when it was exported (seconds since the epoch; see :func:`read_run`).
    """

    path: Path
    preset: str
    stage: int
    beams: int
    seed: int
    final_success: float
    best_success: float
    env_steps: int
    curve: tuple[tuple[int, float], ...]
    steps_to_reach: int | None
    commit: str | None
    stale: str | None
    exported_at: float


def _exported_at(summary: Mapping[str, Any], folder: Path, repo: Path) -> float:
    """The recorded export time; for folders exported before it was recorded, the time of the last commit that
    touched the folder, else its modification time."""
    if summary.get("exported_at"):
        return float(calendar.timegm(time.strptime(summary["exported_at"], "%Y-%m-%dT%H:%M:%SZ")))
    logged = git(repo, "log", "-1", "--format=%ct", "--", str(folder.resolve()))
    if logged.returncode == 0 and logged.stdout.strip():
        return float(logged.stdout.strip())
    return (folder / "eval.json").stat().st_mtime


def read_run(folder: str | os.PathLike, repo: str | os.PathLike, reach: float = REACH_SUCCESS) -> RunRecord:
    """Read one ``<algo>/stage<k>-beams<b>-seed<s>/`` folder (``eval.json``, ``metrics.jsonl``, ``config.yaml``)."""
    folder, repo = Path(folder), Path(repo)
    summary = json.loads((folder / "eval.json").read_text())
    config = yaml.safe_load((folder / "config.yaml").read_text()) if (folder / "config.yaml").is_file() else {}
    named = RUN_FOLDER.fullmatch(folder.name)
    env = config.get("env", {})
    rows = read_jsonl(folder / "metrics.jsonl")
    curve = evaluation_curve(rows)
    reached = first_reaching(rows, reach)
    final = float(summary["success_rate"])
    commit = summary.get("code_commit")
    return RunRecord(
        path=folder,
        preset=config.get("algo", {}).get("name", folder.parent.name),
        stage=int(env.get("stage", named["stage"] if named else 0)),
        beams=int(env.get("beams", named["beams"] if named else 0)),
        seed=int(config.get("seed", named["seed"] if named else 0)),
        final_success=final,
        best_success=max([final, *(s for _, s in curve)]),
        env_steps=int(summary.get("env_steps", curve[-1][0] if curve else 0)),
        curve=tuple(curve),
        steps_to_reach=int(reached[STEP_KEY]) if reached else None,
        commit=commit,
        stale=stale_reason(commit, summary.get("code_dirty"), repo),
        exported_at=_exported_at(summary, folder, repo),
    )


def collect_runs(results_root: str | os.PathLike = "results", repo: str | os.PathLike | None = None,
                 reach: float = REACH_SUCCESS) -> list[RunRecord]:
    """Every ``<results_root>/<algo>/stage<k>-beams<b>-seed<s>/eval.json`` folder (deeper folders, e.g.
    ``variants/``, are not study cells). ``repo``: the git repository whose HEAD decides staleness (default: the
    one holding ``results_root``)."""
    root = Path(results_root)
    if repo is None:
        top = git(root, "rev-parse", "--show-toplevel")
        repo = Path(top.stdout.strip()) if top.returncode == 0 else root
    folders = sorted(p.parent for p in root.glob("*/*/eval.json") if RUN_FOLDER.fullmatch(p.parent.name))
    return [read_run(folder, repo, reach) for folder in folders]


# ------------------------------------------------------------------------------------------------------ cells


@dataclass
class StudyConfig:
    """The study the report compares with (``conf/study/paper.yaml``).

    Attributes:
        algorithms: row name -> the tb3nav algo configs (presets) that run it, in table order.
        best_of_evaluations: rows whose study figure is the best of the run's periodic evaluations; the others
            report the final evaluation.
        success: beams -> row name -> the study's success rates (%) on stages 1..6.
    """

    algorithms: dict[str, list[str]] = field(default_factory=dict)
    best_of_evaluations: list[str] = field(default_factory=list)
    success: dict[int, dict[str, list[int]]] = field(default_factory=dict)

    @property
    def stages(self) -> list[int]:
        rows = [row for table in self.success.values() for row in table.values()]
        return list(range(1, 1 + max((len(row) for row in rows), default=0)))


def bootstrap_ci(values: Sequence[float], *, confidence: float = 0.95, resamples: int = 10_000,
                 seed: int = 0) -> tuple[float | None, float | None, float | None]:
    """``(mean, ci_low, ci_high)`` of ``values`` by TorchRL's percentile bootstrap of the mean, drawn from a
    generator seeded with ``seed`` (the same inputs give the same interval). One value has no spread to resample:
    its interval is ``None``; no value gives ``(None, None, None)``."""
    if len(values) == 0:
        return None, None, None
    if len(values) == 1:
        return float(values[0]), None, None
    import torch
    from torchrl.collectors import bootstrap_estimate

    generator = torch.Generator().manual_seed(seed)
    summary = bootstrap_estimate(torch.tensor(list(values), dtype=torch.float64), statistic="mean",
                                 confidence=confidence, num_resamples=resamples, generator=generator)
    return float(summary["estimate"]), float(summary["ci_low"]), float(summary["ci_high"])


@dataclass
class Cell:
    """One algorithm on one stage at one beam count, over its seeds (fields of ``results/study/table.json``)."""

    algo: str
    preset: str | None
    beams: int
    stage: int
    seeds: int
    success_mean: float | None  # final evaluation
    ci_low: float | None
    ci_high: float | None
    best_success_mean: float | None  # best of each run's evaluations
    best_ci_low: float | None
    best_ci_high: float | None
    env_steps: float | None  # mean over seeds
    steps_to_reach_mean: float | None  # over the seeds that reached REACH_SUCCESS
    reached: int  # seeds that reached it
    study_success: float | None  # the study's figure, as a rate
    study_rule: str  # "best" or "final": which of ours compares with the study's
    stale: bool  # at least one seed is stale
    stale_seeds: int
    folders: list[str] = field(default_factory=list)
    superseded: list[str] = field(default_factory=list)  # older folders of the same seed or another preset

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def newest_per_seed(runs: Sequence[RunRecord]) -> tuple[list[RunRecord], list[RunRecord]]:
    """The runs a cell counts: one preset (the newest export's) and the newest folder of each seed. Returns
    (kept, superseded)."""
    ordered = sorted(runs, key=lambda r: r.exported_at, reverse=True)
    if not ordered:
        return [], []
    preset, kept, seen = ordered[0].preset, [], set()
    for run in ordered:
        if run.preset == preset and run.seed not in seen:
            kept.append(run)
            seen.add(run.seed)
    superseded = [run for run in ordered if run not in kept]
    return sorted(kept, key=lambda r: r.seed), superseded


def mean_or_none(values: Sequence[float]) -> float | None:
    """The mean of ``values``; ``None`` for none."""
    return sum(values) / len(values) if values else None


def build_cell(algo: str, beams: int, stage: int, runs: list[RunRecord], study: StudyConfig, *,
               confidence: float = 0.95, resamples: int = 10_000, seed: int = 0) -> Cell:
    """The cell of ``algo`` on ``stage`` at ``beams`` from the runs of that cell (any preset, any seed)."""
    kept, superseded = newest_per_seed(runs)
    options = dict(confidence=confidence, resamples=resamples, seed=seed)
    final = bootstrap_ci([r.final_success for r in kept], **options)
    best = bootstrap_ci([r.best_success for r in kept], **options)
    reached = [r.steps_to_reach for r in kept if r.steps_to_reach is not None]
    study_row = study.success.get(beams, {}).get(algo)
    stale = [r for r in kept if r.stale]
    return Cell(
        algo=algo, preset=kept[0].preset if kept else None, beams=beams, stage=stage, seeds=len(kept),
        success_mean=final[0], ci_low=final[1], ci_high=final[2],
        best_success_mean=best[0], best_ci_low=best[1], best_ci_high=best[2],
        env_steps=mean_or_none([r.env_steps for r in kept]), steps_to_reach_mean=mean_or_none(reached),
        reached=len(reached),
        study_success=study_row[stage - 1] / 100 if study_row and len(study_row) >= stage else None,
        study_rule="best" if algo in study.best_of_evaluations else "final",
        stale=bool(stale), stale_seeds=len(stale),
        folders=[str(r.path) for r in kept], superseded=[str(r.path) for r in superseded],
    )


def group_runs(runs: Iterable[RunRecord], study: StudyConfig) -> dict[tuple[str, int, int], list[RunRecord]]:
    """``(algorithm, beams, stage)`` -> its runs, for every cell of the study in table order (empty lists
    included). Runs of an algo config the study does not name are left out."""
    row_of = {preset: algo for algo, presets in study.algorithms.items() for preset in presets}
    grouped: dict[tuple[str, int, int], list[RunRecord]] = {
        (algo, beams, stage): [] for beams in sorted(study.success) for algo in study.algorithms
        for stage in study.stages}
    for run in runs:
        key = (row_of.get(run.preset), run.beams, run.stage)
        if key in grouped:
            grouped[key].append(run)
    return grouped


def build_cells(runs: Iterable[RunRecord], study: StudyConfig, **options: Any) -> list[Cell]:
    """Every cell of the study (:func:`group_runs`), empty ones included (``seeds == 0``)."""
    return [build_cell(algo, beams, stage, cell_runs, study, **options)
            for (algo, beams, stage), cell_runs in group_runs(runs, study).items()]


def mean_curve(runs: Sequence[RunRecord], **options: Any) -> dict[str, list[float | None]]:
    """The seeds' evaluation curves on the union of their evaluation steps (each seed linearly interpolated inside
    its own range): ``{"env_steps", "mean", "ci_low", "ci_high", "seeds"}`` per point (an interval needs two
    seeds at that point)."""
    import numpy as np

    grid = sorted({step for run in runs for step, _ in run.curve})
    out: dict[str, list[float | None]] = {"env_steps": [], "mean": [], "ci_low": [], "ci_high": [], "seeds": []}
    for step in grid:
        values = [float(np.interp(step, *zip(*run.curve))) for run in runs
                  if run.curve and run.curve[0][0] <= step <= run.curve[-1][0]]
        mean, low, high = bootstrap_ci(values, **options)
        for key, value in zip(out, (step, mean, low, high, len(values))):
            out[key].append(value)
    return out
