"""The study's whole report from a results tree: export runs, build the cells, write every table, figure and page.

It writes ``<out_dir>/table.json`` / ``.csv`` / ``.md`` (:mod:`tb3nav.platform.study_tables`) and
``curves-beams<B>.png`` (:mod:`tb3nav.platform.study_curves`); with ``docs_dir``, ``results.md`` and
``benchmarks.md`` (:mod:`tb3nav.platform.study_pages`, :mod:`tb3nav.platform.benchmark_page`); with ``readme``,
its results region. A README without the region is refused before anything is written.

Example::

    cells = write_report(Path("results"), Path("results/study"), study, docs_dir=Path("docs"))
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from tb3nav.platform.benchmark_page import BenchmarkTable, benchmarks_markdown
from tb3nav.platform.report import (
    REACH_SUCCESS,
    Cell,
    StudyConfig,
    build_cell,
    collect_runs,
    export_run,
    group_runs,
)
from tb3nav.platform.study_curves import plot_curves
from tb3nav.platform.study_pages import check_readme, readme_block, results_page, rewrite_region
from tb3nav.platform.study_tables import write_table_files

__all__ = ["write_report"]


def write_report(results_root: str | os.PathLike, out_dir: str | os.PathLike, study: StudyConfig, *,
                 runs: Sequence[str] = (), docs_dir: str | os.PathLike | None = None,
                 readme: str | os.PathLike | None = None, benchmarks: Sequence[BenchmarkTable] = (),
                 reach: float = REACH_SUCCESS, confidence: float = 0.95, resamples: int = 10_000,
                 bootstrap_seed: int = 0) -> list[Cell]:
    """Export ``runs`` to ``results_root``, then write every output of the module docstring; returns the cells.
    ``docs_dir`` / ``readme`` empty or ``None``: not written. ``confidence``, ``resamples``, ``bootstrap_seed``:
    the bootstrap of every interval (seeded: the same tree gives the same report)."""
    readme = Path(readme) if readme else None
    if readme is not None:
        check_readme(readme)  # before anything is written
    for run in runs:
        print(f"exported {run} -> {export_run(run, results_root)}")
    options = dict(confidence=confidence, resamples=resamples, seed=bootstrap_seed)
    root, out_dir = Path(results_root), Path(out_dir)
    grouped = group_runs(collect_runs(root, reach=reach), study)
    cells = [build_cell(algo, beams, stage, cell_runs, study, **options)
             for (algo, beams, stage), cell_runs in grouped.items()]
    write_table_files(cells, out_dir, reach)
    for beams in sorted(study.success):
        plot_curves(grouped, beams, out_dir / f"curves-beams{beams}.png", options)
    if docs_dir:
        docs = Path(docs_dir)
        docs.mkdir(parents=True, exist_ok=True)
        (docs / "results.md").write_text(results_page(cells, grouped, root, docs, out_dir, reach))
        (docs / "benchmarks.md").write_text(benchmarks_markdown(root, benchmarks))
    if readme is not None:
        readme.write_text(rewrite_region(readme.read_text(), readme_block(cells)))
    return cells
