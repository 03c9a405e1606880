"""The whole study from one command: its training grid through a Hydra launcher, the export of every finished run
into a results tree, then the report (both tables, the curves, the pages).

    python -m tb3nav.recipes.study                     # make study: conf/study_grid/full.yaml, into results/
    python -m tb3nav.recipes.study study_grid=quick    # make study-quick: a debug grid in minutes, under runs/

A grid (``grids.<name>``) is the sweep of one multirun, ``tb3nav-train -m <jobs> <grid> runs_root=<runs_root>``;
the grids run one after another, each with its launcher's parallelism (``hydra/launcher=local``: joblib, 2 jobs).
Each command is printed as it starts, so any one of them can be run by hand. A chain (``train.curriculum``) is one
job whose links run in order. Run again, finished runs are skipped and killed ones resumed. Then every run under
``runs_root`` whose final evaluation is at its budget is exported and reported by
``tb3nav-report runs=[...] results_root=<results_root> <report>``. A grid that fails does not stop the others
or the report; the exit status is then 1.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides
from tb3nav.platform.report import RUN_FOLDER

__all__ = ["StudyRunConfig", "finished_runs", "run_study", "sweep_command", "report_command"]


@dataclass
class StudyRunConfig:
    """Options of the study recipe (``conf/study_run.yaml``; the grids in ``conf/study_grid/``).

    Attributes:
        runs_root: where the runs go (each at ``<runs_root>/<algo>/stage<k>-beams<b>-seed<s>``).
        results_root: the results tree the finished runs are exported to and the report reads.
        jobs: overrides of every job of every grid (launcher, threads, budget, ...).
        grids: name -> the sweep's overrides (what follows ``tb3nav-train -m``), one multirun each, in order.
        report: overrides of the report recipe (``docs_dir=null``, ...).
    """

    runs_root: str = "runs/study"
    results_root: str = "results"
    jobs: list[str] = field(default_factory=list)
    grids: dict[str, list[str]] = field(default_factory=dict)
    report: list[str] = field(default_factory=list)


ConfigStore.instance().store(name="study_run_schema", node=StudyRunConfig)


def sweep_command(options: StudyRunConfig, grid: str) -> list[str]:
    """The multirun of one grid."""
    return [sys.executable, "-m", "tb3nav.recipes.train", "-m", *options.jobs, *options.grids[grid],
            f"runs_root={options.runs_root}"]


def finished_runs(runs_root: str | Path) -> list[Path]:
    """The run directories under ``runs_root`` whose final ``eval.json`` is at their config's budget."""
    found = []
    for summary in sorted(Path(runs_root).glob("*/*/eval.json")):
        run_dir = summary.parent
        if not (RUN_FOLDER.fullmatch(run_dir.name) and (run_dir / "config.yaml").is_file()):
            continue
        budget = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]["total_env_steps"]
        if json.loads(summary.read_text()).get("env_steps", 0) >= budget:
            found.append(run_dir)
    return found


def report_command(options: StudyRunConfig, runs: list[Path]) -> list[str]:
    """The report over ``runs`` (exported first)."""
    listed = ",".join(f"'{run}'" for run in runs)
    return [sys.executable, "-m", "tb3nav.recipes.report", f"runs=[{listed}]", f"results_root={options.results_root}",
            *options.report]


def _run(command: list[str]) -> int:
    print(f"$ {shlex.join(command)}", flush=True)
    return subprocess.run(command).returncode


def run_study(options: StudyRunConfig) -> int:
    """Every grid, then the export and the report (see the module docstring); returns the exit status."""
    failed = [grid for grid in options.grids if _run(sweep_command(options, grid)) != 0]
    runs = finished_runs(options.runs_root)
    print(f"{len(runs)} finished runs under {options.runs_root}", flush=True)
    if runs and _run(report_command(options, runs)) != 0:
        failed.append("report")
    if failed:
        print(f"error: study: {', '.join(failed)} failed; see the output above, then run the same command again "
              "(finished runs are skipped)", file=sys.stderr)
    return 1 if failed else 0


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="study_run")
def _study(cfg: DictConfig) -> None:
    sys.exit(run_study(OmegaConf.to_object(cfg)))


def main() -> None:
    """Console entry point (``tb3nav-study``)."""
    check_overrides("study_run")
    _study()


if __name__ == "__main__":
    main()
