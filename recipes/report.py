"""Export finished runs to ``results/`` (metrics, eval.json, curve.png) and print the results table.

    python -m tb3nav.recipes.report 'runs=[runs/sac/stage1-beams10-seed0,runs/td3/stage1-beams10-seed0]'
    python -m tb3nav.recipes.report table_out=results/README_table.md     # only the table of what is there
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from tb3nav.platform.report import export_run, results_table


@dataclass
class ReportConfig:
    """Options of the report recipe.

    Attributes:
        runs: run directories to export (each must hold a final ``eval.json``).
        results_root: where ``<algo>/stage<k>-beams<b>-seed<s>/`` folders go.
        table_out: also write the markdown table to this file.
    """

    runs: list[str] = field(default_factory=list)
    results_root: str = "results"
    table_out: Optional[str] = None


ConfigStore.instance().store(name="report_schema", node=ReportConfig)


@hydra.main(version_base="1.3", config_path="pkg://tb3nav.conf", config_name="report")
def _report(cfg: DictConfig) -> None:
    for run in cfg.runs:
        print(f"exported {run} -> {export_run(run, cfg.results_root)}")
    table = results_table(cfg.results_root)
    if cfg.table_out:
        Path(cfg.table_out).write_text(table + "\n")
    print(table)


def main() -> None:
    _report()


if __name__ == "__main__":
    main()
