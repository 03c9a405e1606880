"""The study's tables as Markdown, and the table files ``table.json`` / ``table.csv`` / ``table.md``.

A cell reads ``85 [62, 100] n=3 · 100 †``: our mean success (%) over seeds, its bootstrap interval, the number of
seeds, the study's figure after ``·``, and :data:`STALE_MARK` when a seed is stale (:mod:`tb3nav.platform.report`).

Example::

    cells = build_cells(collect_runs("results"), study)
    write_table_files(cells, Path("results/study"), reach=REACH_SUCCESS)
    print(study_rule_table(cells))
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Iterable, Sequence

from tb3nav.platform.report import Cell, mean_or_none

__all__ = [
    "STALE_MARK",
    "CELL_TEXT_KEY",
    "pct",
    "markdown_row",
    "cell_text",
    "success_table",
    "reach_table",
    "study_rule_table",
    "stale_note",
    "tables_markdown",
    "write_table_files",
]

STALE_MARK = "†"
CELL_TEXT_KEY = ("Each cell: our mean success (%) over seeds, its 95 % bootstrap interval over seeds (from two "
                 "seeds on), the number of seeds, and after `·` the study's figure. The mean column: ours over the "
                 "stages that have runs, the study's over the same stages.")


def pct(value: float | None) -> str:
    """A rate as a whole percentage; ``–`` for none."""
    return "–" if value is None else f"{100 * value:.0f}"


def markdown_row(values: Iterable[str]) -> str:
    """One Markdown table row: ``| a | b |``."""
    return "| " + " | ".join(values) + " |"


def _figure(cell: Cell, figure: str) -> tuple[float | None, float | None, float | None]:
    """``(mean, ci_low, ci_high)`` of the ``"best"`` or the ``"final"`` evaluation."""
    if figure == "best":
        return cell.best_success_mean, cell.best_ci_low, cell.best_ci_high
    return cell.success_mean, cell.ci_low, cell.ci_high


def cell_text(cell: Cell, figure: str) -> str:
    """``85 [62, 100] n=3 · 100 †``: ours (its 95 % interval, seeds), the study's, the stale mark."""
    if cell.seeds == 0:
        return f"– · {pct(cell.study_success)}"
    mean, low, high = _figure(cell, figure)
    interval = f" [{pct(low)}, {pct(high)}]" if low is not None else ""
    stale = f" {STALE_MARK}" if cell.stale else ""
    return f"{pct(mean)}{interval} n={cell.seeds} · {pct(cell.study_success)}{stale}"


def _row_mean(cells: Sequence[Cell], figure: str) -> str:
    """Our mean over the stages that have runs, the study's over the same stages (all of them if none has)."""
    covered = [c for c in cells if c.seeds] or list(cells)
    ours = [_figure(c, figure)[0] for c in covered if c.seeds]
    study = [c.study_success for c in covered if c.study_success is not None]
    partial = f" ({len(ours)} of {len(cells)} stages)" if ours and len(ours) < len(cells) else ""
    return f"{pct(mean_or_none(ours))}{partial} · {pct(mean_or_none(study))}"


def _rows(cells: Iterable[Cell], beams: int) -> tuple[list[int], dict[str, list[Cell]]]:
    """(the stages of a row, algorithm -> its cells at ``beams`` in stage order)."""
    rows: dict[str, list[Cell]] = {}
    for cell in cells:
        if cell.beams == beams:
            rows.setdefault(cell.algo, []).append(cell)
    stages = [c.stage for c in next(iter(rows.values()))] if rows else []
    return stages, rows


def _header(stages: Sequence[int], first: str, last: str | None = "mean") -> list[str]:
    columns = [first, *(f"S{s}" for s in stages), *([last] if last else [])]
    return [markdown_row(columns), "|" + " --- |" + " ---: |" * (len(columns) - 1)]


def success_table(cells: Sequence[Cell], beams: int, figure: str) -> str:
    """Rows: algorithms (their preset beside); columns: stages and the mean over the stages that have runs."""
    stages, rows = _rows(cells, beams)
    lines = _header(stages, "algo")
    for algo, row in rows.items():
        presets = sorted({c.preset for c in row if c.preset})
        name = f"{algo} (`{'`, `'.join(presets)}`)" if presets else algo
        lines.append(markdown_row([name, *(cell_text(c, figure) for c in row), _row_mean(row, figure)]))
    return "\n".join(lines)


def _reach_text(cell: Cell) -> str:
    if not cell.seeds:
        return "–"
    if cell.reached:
        return f"{cell.steps_to_reach_mean:,.0f} ({cell.reached}/{cell.seeds})"
    return f"never (0/{cell.seeds})"


def reach_table(cells: Sequence[Cell], beams: int, reach: float) -> str:
    """Mean env steps to the first evaluation at or above ``reach``, over the seeds that got there (k/n)."""
    stages, rows = _rows(cells, beams)
    lines = _header(stages, f"algo: env steps to {reach:.0%}", last=None)
    lines += [markdown_row([algo, *(_reach_text(c) for c in row)]) for algo, row in rows.items()]
    return "\n".join(lines)


def study_rule_table(cells: Sequence[Cell]) -> str:
    """The README's table: for each row the figure the study reports (DreamerV3: best evaluation; the others:
    final), ours · the study's, both beam counts."""
    blocks = []
    for beams in sorted({c.beams for c in cells}):
        stages, rows = _rows(cells, beams)
        lines = _header(stages, f"{beams} beams")
        for algo, row in rows.items():
            rule = row[0].study_rule
            label = f"{algo} ({'best evaluation' if rule == 'best' else 'final evaluation'})"
            lines.append(markdown_row([label, *(cell_text(c, rule) for c in row), _row_mean(row, rule)]))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def stale_note(cells: Sequence[Cell]) -> str:
    """How many cells have runs, and how many of those hold a stale seed."""
    with_runs = [c for c in cells if c.seeds]
    stale = [c for c in with_runs if c.stale]
    return (f"{len(with_runs)} of {len(cells)} cells have runs; {len(stale)} of them hold at least one stale seed "
            f"({STALE_MARK}: made by code whose `envs/`, `modules/` or `platform/` differ from this commit's, or "
            "with no commit recorded; their commands may not reproduce them).")


def tables_markdown(cells: Sequence[Cell], reach: float, figures_dir: str | None) -> str:
    """Per beam count: the final and the best success tables, the env-steps-to-``reach`` table and (with
    ``figures_dir``) a link to its curve figure."""
    parts = [stale_note(cells), CELL_TEXT_KEY]
    for beams in sorted({c.beams for c in cells}):
        parts += [f"## {beams} beams", "### Final evaluation (100 episodes at the end of each run)",
                  success_table(cells, beams, "final"),
                  "### Best of each run's evaluations (the study's rule for DreamerV3)",
                  success_table(cells, beams, "best"), f"### Env steps to reach {reach:.0%}",
                  reach_table(cells, beams, reach)]
        if figures_dir is not None:
            parts.append(f"![learning curves, {beams} beams]({figures_dir}/curves-beams{beams}.png)")
    return "\n\n".join(parts)


def write_table_files(cells: Sequence[Cell], out_dir: Path, reach: float) -> None:
    """``table.json`` (one record per cell), ``table.csv`` (lists joined by ``;``) and ``table.md``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    records = [c.to_dict() for c in cells]
    (out_dir / "table.json").write_text(json.dumps(records, indent=1) + "\n")
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(records[0]))
    writer.writeheader()
    for record in records:
        writer.writerow({k: ";".join(v) if isinstance(v, list) else v for k, v in record.items()})
    (out_dir / "table.csv").write_text(buffer.getvalue())
    (out_dir / "table.md").write_text(tables_markdown(cells, reach, figures_dir=None) + "\n")
