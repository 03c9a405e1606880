"""The study's report from a results tree (:func:`tb3nav.platform.study_report.write_report`): both tables, the
learning curves, env steps to 90 %, the docs pages and the README's results region.

    python -m tb3nav.recipes.report                        # or: tb3nav-report
    python -m tb3nav.recipes.report 'runs=[runs/sac/stage1-beams10-seed0]'   # export these runs first
    python -m tb3nav.recipes.report readme=null docs_dir=null                # only results/study/

A README without the ``<!-- results:start -->`` ... ``<!-- results:end -->`` region (checked before anything is
written) or a run that is not a finished one prints one line ``error: ...`` and exits with status 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides
from tb3nav.platform.benchmark_page import BenchmarkTable
from tb3nav.platform.report import REACH_SUCCESS, Cell, StudyConfig
from tb3nav.platform.study_report import write_report
from tb3nav.platform.study_tables import stale_note, study_rule_table


@dataclass
class ReportConfig:
    """Options of the report recipe (the arguments of :func:`write_report`).

    Attributes:
        runs: run directories to export to ``results_root`` first (each must hold a final ``eval.json``).
        results_root: the results tree.
        out_dir: where ``table.json`` / ``.csv`` / ``.md`` and the curve figures go.
        docs_dir: where ``results.md`` and ``benchmarks.md`` go (``null``: not written).
        readme: the README whose results region is rewritten (``null``: none).
        study: the study compared with (``study=paper``).
        reach: the success rate of the "env steps to reach" table.
        confidence: coverage of the bootstrap intervals.
        resamples: bootstrap resamples per interval.
        bootstrap_seed: seed of the bootstrap's generator.
        benchmarks: the benchmark files of ``benchmarks.md``.
    """

    runs: list[str] = field(default_factory=list)
    results_root: str = "results"
    out_dir: str = "${results_root}/study"
    docs_dir: Optional[str] = "docs"
    readme: Optional[str] = "README.md"
    study: StudyConfig = field(default_factory=StudyConfig)
    reach: float = REACH_SUCCESS
    confidence: float = 0.95
    resamples: int = 10_000
    bootstrap_seed: int = 0
    benchmarks: list[BenchmarkTable] = field(default_factory=list)


ConfigStore.instance().store(name="report_schema", node=ReportConfig)
ConfigStore.instance().store(group="study", name="study_schema", node=StudyConfig)


def report(cfg: DictConfig) -> list[Cell]:
    """Export ``cfg.runs``, then write every table, figure and page; returns the cells."""
    options: ReportConfig = OmegaConf.to_object(cfg)
    return write_report(**vars(options))


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="report")
def _report(cfg: DictConfig) -> None:
    try:
        cells = report(cfg)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(study_rule_table(cells))
    print(stale_note(cells))
    print(f"wrote {cfg.out_dir}/table.json ({len(cells)} cells)")


def main() -> None:
    """Console entry point (``tb3nav-report``)."""
    check_overrides("report")
    _report()


if __name__ == "__main__":
    main()
