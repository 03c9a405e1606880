"""The whole study from one command: its training grid through a Hydra launcher, the export of every finished run
into a results tree, then the report (both tables, the curves, the pages).

    python -m tb3nav.recipes.study                     # make study: conf/study_grid/full.yaml, into results/
    python -m tb3nav.recipes.study study_grid=quick    # make study-quick: a debug grid in minutes, under runs/
    python -m tb3nav.recipes.study train=false         # export, publish and report the runs finished so far

A grid (``grids.<name>``) is the sweep of one multirun, ``tb3nav-train -m <jobs> <grid> runs_root=<runs_root>``;
the grids run one after another, each with its launcher's parallelism (``hydra/launcher=local``: joblib, 2 jobs).
Each command is printed as it starts, so any one of them can be run by hand. A chain (``train.curriculum``) is one
job whose links run in order. Run again, finished runs are skipped and killed ones resumed. Then every run under
``runs_root`` whose final evaluation is at its budget is exported and reported by
``tb3nav-report runs=[...] results_root=<results_root> <report>``. A grid that fails does not stop the others
or the report; the exit status is then 1.

A chain's link outlives its run directory: the export also copies the final checkpoint (``last.pt``, without the
replay buffer, which is a file of its own) of every run at a stage that a chain of the grids continues from into
its results folder, and a study run on a machine whose ``runs_root`` lacks that link gives the run directory back
from the results folder first (:func:`restore_links`). The loop then finds the link finished, and the next link
starts from the very checkpoint it would have started from (``eval.json``'s ``init_from.sha256`` tells). A link of
other code than today's (a stale results folder) is not given back: the chain trains it again.
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides
from tb3nav.platform.files import atomic_write, file_sha256
from tb3nav.platform.provenance import SOURCE_REPO
from tb3nav.platform.report import RUN_FOLDER, stale_reason

__all__ = ["StudyRunConfig", "chained_stages", "finished_runs", "publish_links", "restore_links", "run_study",
           "sweep_command", "report_command"]

#: A link's final checkpoint, in its run directory and in its results folder.
LINK_CHECKPOINT = "last.pt"
#: What a given-back run directory gets from its results folder: what the loop's "finished" check reads (eval.json,
#: last.pt), and what the run's own files would show.
RESTORED_FILES = ("config.yaml", "eval.json", "metrics.jsonl", "eval.csv", LINK_CHECKPOINT)
#: Marks a run directory given back from a results folder (which it is not exported to again).
RESTORED_MARK = "restored_from.txt"


@dataclass
class StudyRunConfig:
    """Options of the study recipe (``conf/study_run.yaml``; the grids in ``conf/study_grid/``).

    Attributes:
        runs_root: where the runs go (each at ``<runs_root>/<algo>/stage<k>-beams<b>-seed<s>``).
        results_root: the results tree the finished runs are exported to and the report reads.
        jobs: overrides of every job of every grid (launcher, threads, budget, ...).
        grids: name -> the sweep's overrides (what follows ``tb3nav-train -m``), one multirun each, in order.
        report: overrides of the report recipe (``docs_dir=null``, ...).
        train: ``false`` runs no grid: only the give-back, the export with the chain links' checkpoints and the
            report of the runs finished so far (to land them while others are still training).
    """

    runs_root: str = "runs/study"
    results_root: str = "results"
    jobs: list[str] = field(default_factory=list)
    grids: dict[str, list[str]] = field(default_factory=dict)
    report: list[str] = field(default_factory=list)
    train: bool = True


ConfigStore.instance().store(name="study_run_schema", node=StudyRunConfig)


def sweep_command(options: StudyRunConfig, grid: str) -> list[str]:
    """The multirun of one grid."""
    return [sys.executable, "-m", "tb3nav.recipes.train", "-m", *options.jobs, *options.grids[grid],
            f"runs_root={options.runs_root}"]


def finished_runs(runs_root: str | Path) -> list[Path]:
    """The run directories under ``runs_root`` whose final ``eval.json`` is at their config's budget (but those given
    back by :func:`restore_links`: their results folder is there already)."""
    found = []
    for summary in sorted(Path(runs_root).glob("*/*/eval.json")):
        run_dir = summary.parent
        if not (RUN_FOLDER.fullmatch(run_dir.name) and (run_dir / "config.yaml").is_file()):
            continue
        if (run_dir / RESTORED_MARK).exists():
            continue
        budget = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]["total_env_steps"]
        if json.loads(summary.read_text()).get("env_steps", 0) >= budget:
            found.append(run_dir)
    return found


def chained_stages(options: StudyRunConfig) -> set[int]:
    """The stages that a chain of the grids continues from: every link of a ``train.curriculum`` but its last."""
    stages: set[int] = set()
    for overrides in options.grids.values():
        for item in overrides:
            key, _, value = item.partition("=")
            if key == "train.curriculum":
                for chain in yaml.safe_load(f"[{value}]"):  # "[4,5,6],[3]": a sweep over chains
                    stages.update(int(stage) for stage in chain[:-1])
    return stages


def _results_folder(options: StudyRunConfig, run_dir: Path) -> Path:
    return Path(options.results_root) / run_dir.parent.name / run_dir.name  # <algo>/stage<k>-beams<b>-seed<s>


def publish_links(options: StudyRunConfig, runs: list[Path]) -> list[Path]:
    """Copy the final checkpoint of each run of ``runs`` at a :func:`chained_stages` stage into its results folder
    (exported already); returns the files written."""
    stages, written = chained_stages(options), []
    for run_dir in runs:
        source, target = run_dir / LINK_CHECKPOINT, _results_folder(options, run_dir) / LINK_CHECKPOINT
        exported = (target.parent / "eval.json").is_file()
        if int(RUN_FOLDER.fullmatch(run_dir.name)["stage"]) not in stages or not (source.is_file() and exported):
            continue
        if target.is_file() and file_sha256(target) == file_sha256(source):
            continue
        with source.open("rb") as checkpoint:  # whole or absent: a killed copy leaves no last.pt to give back
            written.append(atomic_write(target, lambda out: shutil.copyfileobj(checkpoint, out)))
    return written


def restore_links(options: StudyRunConfig) -> list[Path]:
    """Give back the run directory of every link whose results folder holds its final checkpoint, where
    ``runs_root`` lacks it and the folder is not stale (see the module docstring); returns the directories made."""
    restored = []
    for checkpoint in sorted(Path(options.results_root).glob(f"*/*/{LINK_CHECKPOINT}")):
        folder = checkpoint.parent
        run_dir = Path(options.runs_root) / folder.parent.name / folder.name
        if run_dir.exists() or not RUN_FOLDER.fullmatch(folder.name):
            continue
        summary = json.loads((folder / "eval.json").read_text())
        if stale_reason(summary.get("code_commit"), summary.get("code_dirty"), SOURCE_REPO):
            continue
        partial = run_dir.with_name(f".{run_dir.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        for name in RESTORED_FILES:
            if (folder / name).is_file():
                shutil.copyfile(folder / name, partial / name)
        (partial / RESTORED_MARK).write_text(f"{folder}\n")
        partial.rename(run_dir)
        restored.append(run_dir)
    return restored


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
    for run_dir in restore_links(options):
        print(f"{run_dir}: given back from {_results_folder(options, run_dir)} (a finished chain link)", flush=True)
    failed = [grid for grid in options.grids if _run(sweep_command(options, grid)) != 0] if options.train else []
    runs = finished_runs(options.runs_root)
    print(f"{len(runs)} finished runs under {options.runs_root}", flush=True)
    if runs and _run(report_command(options, runs)) != 0:
        failed.append("report")
    for path in publish_links(options, runs):
        print(f"{path}: the chain's next link can start from it", flush=True)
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
