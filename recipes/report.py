"""The study's report from a results tree (:func:`tb3nav.platform.study_report.write_report`): both tables, the
learning curves, env steps to 90 %, the docs pages and the README's results region.

    python -m tb3nav.recipes.report                        # or: tb3nav-report
    python -m tb3nav.recipes.report 'runs=[runs/sac/stage1-beams10-seed0]'   # export these runs first
    python -m tb3nav.recipes.report readme=null docs_dir=null                # only results/study/

A README without the ``<!-- results:start -->`` ... ``<!-- results:end -->`` region (checked before anything is
written) or a run that is not a finished one prints one line ``error: ...`` and exits with status 2.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tb3nav.platform.cli import check_overrides
from tb3nav.platform.benchmark_page import BenchmarkTable
from tb3nav.platform.checkpoint import CheckpointError
from tb3nav.platform.files import file_sha256
from tb3nav.platform.policy import POLICY_NAME
from tb3nav.platform.report import REACH_SUCCESS, Cell, StudyConfig, export_run, mean_or_none
from tb3nav.platform.study_pages import check_readme, rewrite_region
from tb3nav.platform.study_report import write_report
from tb3nav.platform.study_tables import STALE_MARK, _rows, stale_note, study_rule_table
from tb3nav.recipes.best_policy import evaluation_rates, publish_best_policy
from tb3nav.recipes.fresh_eval import FRESH_EVAL, fresh_evaluation, fresh_success, picked_policy
from tb3nav.recipes.probe_actions import probe_actions
from tb3nav.recipes.published_exports import PUBLISHED, publish_exports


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
        published_exports: results folders (under ``results_root``) whose ONNX / TorchScript export and its
            evaluation are kept of their present policy (:mod:`tb3nav.recipes.published_exports`).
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
    published_exports: list[str] = field(default_factory=lambda: list(PUBLISHED))


ConfigStore.instance().store(name="report_schema", node=ReportConfig)
ConfigStore.instance().store(group="study", name="study_schema", node=StudyConfig)


#: The README region of :func:`comparison_paragraphs` (after the results region).
COMPARISON_START, COMPARISON_END = "<!-- comparison:start -->", "<!-- comparison:end -->"
#: Points of success rate from which a stage is named as above or below the study's figure.
NAMED_DIFFERENCE = 0.10
#: A run is still rising at its budget when its final evaluation is its best, under 100 %, and this much above the
#: one before.
RISING = 0.05
#: A results folder's action probe (``tb3nav-probe-actions`` on its policy), made by the report where missing or of
#: another policy.
ACTION_PROBE = "actions_policy.json"
#: A policy is saturated when at least this share of its probed steps has every action on a bound (a constant or
#: bang-bang actor); SAC's and DreamerV3's stochastic policies and the 10-beam model-free ones stay far below it.
SATURATED = 0.5


def still_rising(cell: Cell) -> bool:
    """Whether any seed of ``cell`` ends on its best evaluation, under 100 % and :data:`RISING` above the one
    before."""
    for folder in cell.folders:
        rates = evaluation_rates(folder)
        if len(rates) >= 2 and max(rates[:-1]) <= rates[-1] < 1.0 and rates[-1] - rates[-2] >= RISING:
            return True
    return False


def probe_missing_actions(cells: Sequence[Cell]) -> None:
    """Write the action probe of every results folder that has a policy and no probe of it yet. A stale policy today's
    code cannot rebuild is named on stderr and left unprobed (an older probe beside it no longer counts)."""
    for folder in sorted({Path(f) for c in cells for f in c.folders}):
        if (folder / POLICY_NAME).is_file() and not _probe_is_current(folder):
            try:
                probe_actions(folder / POLICY_NAME, out=folder / ACTION_PROBE)
            except CheckpointError as error:
                print(f"action probe skipped: {error}", file=sys.stderr)


def evaluate_missing_fresh(cells: Sequence[Cell]) -> None:
    """Write the fresh evaluation (:mod:`tb3nav.recipes.fresh_eval`) of every folder of a best-of cell that has none
    of its present picked policy. A stale policy today's code cannot rebuild is named on stderr and left out."""
    for folder in sorted({Path(f) for c in cells if c.study_rule == "best" for f in c.folders}):
        if picked_policy(folder) is not None and fresh_success(folder) is None:
            try:
                fresh_evaluation(folder)
            except CheckpointError as error:
                print(f"fresh evaluation skipped: {error}", file=sys.stderr)


def _fresh_mean(cell: Cell) -> float | None:
    """The mean over ``cell``'s seeds of their picked policies' fresh success, where every seed has one."""
    rates = [fresh_success(folder) for folder in cell.folders]
    return None if None in rates else mean_or_none(rates)


def _probe_is_current(folder: Path) -> bool:
    """Whether ``folder``'s action probe is of its present policy (the sha256 it names): a run exported again, trained
    on to a larger budget or made again by newer code, brings a new policy that its old probe no longer describes."""
    probe, policy = folder / ACTION_PROBE, folder / POLICY_NAME
    return (probe.is_file() and policy.is_file()
            and json.loads(probe.read_text()).get("policy_sha256") == file_sha256(policy))


def saturated(cell: Cell) -> bool:
    """Whether the current action probe of any seed of ``cell`` found every action on a bound at :data:`SATURATED` of
    the steps or more."""
    for folder in cell.folders:
        path = Path(folder) / ACTION_PROBE
        if _probe_is_current(Path(folder)) and json.loads(path.read_text())["share_all_on_bounds"] >= SATURATED:
            return True
    return False


def _ours(cell: Cell) -> float | None:
    """Our figure that compares with the study's: the best evaluation where the study took the best (DreamerV3)."""
    return cell.best_success_mean if cell.study_rule == "best" else cell.success_mean


def _row_sentence(algo: str, row: Sequence[Cell]) -> str:
    """One row against the study: the means over the stages that have runs, and the stages that differ most."""
    covered = [c for c in row if c.seeds and _ours(c) is not None and c.study_success is not None]
    if not covered:
        return f"{algo}: no runs yet."
    ours = sum(_ours(c) for c in covered) / len(covered)
    study = sum(c.study_success for c in covered) / len(covered)
    low, high = min(c.seeds for c in covered), max(c.seeds for c in covered)
    rule = "best" if covered[0].study_rule == "best" else "final"
    text = (f"{algo} ({rule} evaluation, {low if low == high else f'{low}-{high}'} seed{'s' if high > 1 else ''}): "
            f"{100 * ours:.0f} % against the study's {100 * study:.0f} % over {len(covered)} of {len(row)} stages")
    differ = {"above": [c for c in covered if _ours(c) - c.study_success >= NAMED_DIFFERENCE],
              "below": [c for c in covered if c.study_success - _ours(c) >= NAMED_DIFFERENCE]}
    named = [f"{side} it on " + ", ".join(f"S{c.stage} ({100 * _ours(c):.0f} vs {100 * c.study_success:.0f})"
                                         for c in cells)
             for side, cells in differ.items() if cells]
    within = len(covered) - sum(len(cells) for cells in differ.values())
    if within:
        named.append(f"within {100 * NAMED_DIFFERENCE:.0f} points on {within}")
    intervals = [(c, lo, hi) for c in covered for lo, hi in [_interval(c)] if lo is not None]
    if intervals:
        inside = sum(lo <= c.study_success <= hi for c, lo, hi in intervals)
        named.append(f"the study's figure inside our 95 % interval on {inside} of {len(intervals)}")
    fresh = {c.stage: _fresh_mean(c) for c in covered if rule == "best"}
    fresh = {stage: rate for stage, rate in fresh.items() if rate is not None}
    if fresh:
        stages = ", ".join(f"S{stage} {100 * rate:.0f}" for stage, rate in fresh.items())
        plural = "s" if len(fresh) > 1 else ""
        named.append(f"the picked policies on fresh episodes ({FRESH_EVAL}.json): "
                     f"{100 * mean_or_none(list(fresh.values())):.0f} % over {len(fresh)} stage{plural} ({stages})")
    rising = [f"S{c.stage}" for c in covered if still_rising(c)]
    if rising:
        named.append(f"still rising at the budget on {', '.join(rising)}")
    on_bounds = [f"S{c.stage}" for c in covered if saturated(c)]
    if on_bounds:
        named.append(f"actions saturated on the action bounds ({ACTION_PROBE}) on {', '.join(on_bounds)}")
    stale = [f"S{c.stage}" for c in covered if c.stale]
    if stale:
        named.append(f"stale ({STALE_MARK}): {', '.join(stale)}")
    return text + "; " + "; ".join(named) + "."


def _interval(cell: Cell) -> tuple[float | None, float | None]:
    return (cell.best_ci_low, cell.best_ci_high) if cell.study_rule == "best" else (cell.ci_low, cell.ci_high)


def comparison_paragraphs(cells: Sequence[Cell]) -> str:
    """One paragraph per beam count comparing each algorithm's row with the study's (generated from the cells)."""
    paragraphs = []
    for beams in sorted({c.beams for c in cells}):
        _, rows = _rows(cells, beams)
        sentences = " ".join(_row_sentence(algo, row) for algo, row in rows.items())
        paragraphs.append(f"**{beams} beams, against the study.** {sentences}")
    return "\n\n".join(paragraphs)


def _write_comparison(readme: Path, cells: Sequence[Cell]) -> None:
    text = readme.read_text()
    if COMPARISON_START in text and COMPARISON_END in text.partition(COMPARISON_START)[2]:
        readme.write_text(rewrite_region(text, comparison_paragraphs(cells), COMPARISON_START, COMPARISON_END))


def report(cfg: DictConfig) -> list[Cell]:
    """Export ``cfg.runs`` (with their best evaluation's policy where it beats the final one), then write every
    table, figure and page, the action probes and the best-of cells' fresh evaluations that are missing, the
    published exports that are not of their folder's policy (and, where the README has the comparison region, its
    paragraphs); returns the cells."""
    options: ReportConfig = OmegaConf.to_object(cfg)
    if options.readme:
        check_readme(Path(options.readme))  # before anything is written
    for run in options.runs:
        folder = export_run(run, options.results_root)
        print(f"exported {run} -> {folder}")
        publish_best_policy(run, folder)
    cells = write_report(**{k: v for k, v in vars(options).items() if k not in ("runs", "published_exports")})
    probe_missing_actions(cells)
    evaluate_missing_fresh(cells)
    publish_exports(options.results_root, options.published_exports)
    if options.readme:
        _write_comparison(Path(options.readme), cells)
    return cells


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="report")
def _report(cfg: DictConfig) -> None:
    try:
        cells = report(cfg)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(study_rule_table(cells))
    print(comparison_paragraphs(cells))
    print(stale_note(cells))
    print(f"wrote {cfg.out_dir}/table.json ({len(cells)} cells)")


def main() -> None:
    """Console entry point (``tb3nav-report``)."""
    check_overrides("report")
    _report()


if __name__ == "__main__":
    main()
