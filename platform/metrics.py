"""One metrics interface with sinks: ``metrics.jsonl`` (always), ``metrics.csv`` (always), wandb (offline by default).

Every row is a flat dict of scalars keyed ``train/…``, ``eval/…`` or ``time/…`` and always carries
``train/env_steps``, the step axis of every sink. On resume, :meth:`MetricLogger.truncate_after` drops the rows
written after the checkpoint's step, so the files continue without gaps or duplicates.

Example::

    logger = MetricLogger(run_dir, wandb_run=None)
    logger.log({"train/env_steps": 64, "train/loss": 0.5})
    logger.close()
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

from tb3nav.platform.files import atomic_write_text

__all__ = ["MetricLogger", "read_jsonl", "start_wandb", "STEP_KEY"]

#: The step axis of every row (env steps collected so far).
STEP_KEY = "train/env_steps"


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a ``metrics.jsonl``; a torn last line (a run killed mid-write) is dropped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    lines = path.read_text().splitlines()
    for index, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if index == len(lines) - 1:
                break  # a torn final write: the checkpoint never covered it
            raise ValueError(f"{path}: line {index + 1} is not valid JSON") from None
    return rows


def _scalar(value: Any) -> float | int | bool | str:
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # JSON has no NaN/inf
    return value


class MetricLogger:
    """Writes metric rows to ``metrics.jsonl`` and ``metrics.csv`` in ``run_dir`` and to an optional wandb run.

    Args:
        run_dir: the run's directory (must exist).
        wandb_run: a started ``wandb`` run (see :func:`start_wandb`) or ``None``.

    Each row rewrites both files atomically (:mod:`tb3nav.platform.files`): a run killed, or a disk filling up, in
    the middle of a write leaves the previous files whole, and the rows are few (one per ``logger.log_every`` env
    steps and per evaluation). The CSV header is the union of every key seen.
    """

    def __init__(self, run_dir: str | os.PathLike, wandb_run: Any = None):
        self.run_dir = Path(run_dir)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        self.csv_path = self.run_dir / "metrics.csv"
        self.wandb_run = wandb_run
        self.rows: list[dict[str, Any]] = read_jsonl(self.jsonl_path)

    def _rewrite(self) -> None:
        columns: dict[str, None] = {}
        for row in self.rows:
            columns.update(dict.fromkeys(row))
        table = io.StringIO()
        writer = csv.DictWriter(table, fieldnames=list(columns))
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.jsonl_path, "".join(json.dumps(row) + "\n" for row in self.rows))
        atomic_write_text(self.csv_path, table.getvalue())

    def truncate_after(self, env_steps: int) -> int:
        """Drop every row past ``env_steps`` (rows a killed run wrote after its last checkpoint); returns how many."""
        kept = [row for row in self.rows if row.get(STEP_KEY, 0) <= env_steps]
        dropped = len(self.rows) - len(kept)
        self.rows = kept
        self._rewrite()
        return dropped

    def log(self, metrics: Mapping[str, Any], media: Mapping[str, Any] | None = None) -> None:
        """Append one row (must hold ``train/env_steps``); ``media`` (wandb objects such as videos) go to wandb only."""
        if STEP_KEY not in metrics:
            raise ValueError(f"metrics row must hold {STEP_KEY!r}; got keys {sorted(metrics)}")
        row = {key: _scalar(value) for key, value in metrics.items()}
        self.rows.append(row)
        self._rewrite()
        if self.wandb_run is not None:
            self.wandb_run.log({**row, **(media or {})})

    def close(self) -> None:
        if self.wandb_run is not None:
            self.wandb_run.finish()
            self.wandb_run = None


def start_wandb(
    run_dir: str | os.PathLike, *, run_id: str, name: str, project: str, mode: str, config: Mapping[str, Any]
) -> Any:
    """Start (or resume, same ``run_id``) a wandb run stored under ``run_dir/wandb``.

    ``mode`` is used unless the ``WANDB_MODE`` environment variable is set (it wins, as wandb documents). Every
    metric is plotted against ``train/env_steps`` (``define_metric``), so a resumed run's rows line up.
    """
    import wandb

    mode = os.environ.get("WANDB_MODE") or mode
    run = wandb.init(
        project=project,
        name=name,
        id=run_id,
        resume="allow",
        dir=str(run_dir),
        mode=mode,
        config=dict(config),
        settings=wandb.Settings(silent=True),
    )
    run.define_metric(STEP_KEY)
    run.define_metric("*", step_metric=STEP_KEY)
    return run
