"""``docs/benchmarks.md``: one Markdown table per benchmark record file under ``results/`` (``bench_*.json``).

A file may hold a list of records, a dict holding one list of records (its other scalar fields apply to all of
them), or one record; nested dicts become dotted keys. A missing or unreadable file is listed, not an error.

Example::

    tables = [BenchmarkTable(file="bench_env.json", title="Env throughput", command="make bench-env")]
    Path("docs/benchmarks.md").write_text(benchmarks_markdown(Path("results"), tables))
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from tb3nav.platform.study_pages import GENERATED
from tb3nav.platform.study_tables import markdown_row

__all__ = ["BenchmarkTable", "benchmarks_markdown", "dotted_keys", "records_markdown"]


@dataclass
class BenchmarkTable:
    """One benchmark record file shown in ``benchmarks.md``.

    Attributes:
        file: its path under ``results_root``.
        title: the section title.
        command: the command that writes it.
        columns: the fields shown, those present in the records; empty: every scalar field that varies.
    """

    file: str = "???"
    title: str = "???"
    command: str = ""
    columns: list[str] = field(default_factory=list)


def benchmarks_markdown(root: Path, tables: Sequence[BenchmarkTable]) -> str:
    """The whole page: a section per table, its records read from ``root / table.file``."""
    parts = [GENERATED.format(source=f"`{root}/bench_*.json`"), "# Benchmarks",
             "Measured on the machines named in each record (`cpu_count`, `load_avg_1min`: other jobs ran beside "
             "most of them). Every figure below is read from the JSON record; nothing is typed by hand."]
    for table in tables:
        parts += [f"## {table.title} (`{root.name}/{table.file}`)", records_markdown(root / table.file, table)]
    return "\n\n".join(parts) + "\n"


def dotted_keys(record: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as dotted keys (``pybullet_vs_tensor.max_m``)."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out.update(dotted_keys(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _records(data: Any) -> tuple[list[dict[str, Any]], dict[str, Any]] | None:
    """(records, fields of the file itself) of a benchmark file, in the shapes of the module docstring; ``None``
    for any other shape."""
    if isinstance(data, list) and data and all(isinstance(r, dict) for r in data):
        return [dotted_keys(r) for r in data], {}
    if isinstance(data, dict):
        lists = [v for v in data.values() if isinstance(v, list) and v and all(isinstance(r, dict) for r in v)]
        if not lists:
            return [dotted_keys(data)], {}
        return [dotted_keys(r) for r in lists[0]], {k: v for k, v in data.items() if _scalar(v)}
    return None


def _scalar(value: Any) -> bool:
    return value is None or isinstance(value, (str, int, float, bool))


def records_markdown(path: Path, table: BenchmarkTable) -> str:
    """The section body of one file: its record count, the fields common to all records, then the table of
    ``table.columns`` (or the varying fields); a line saying why when the file is missing or unreadable."""
    how = f" (`{table.command}`)" if table.command else ""
    if not path.is_file():
        return f"Not measured yet{how}."
    try:
        found = _records(json.loads(path.read_text()))
    except json.JSONDecodeError as error:
        return f"`{path.name}` is not valid JSON ({error}); rerun{how}."
    if not found:
        return f"`{path.name}` holds no records in a shape this page reads (a list of flat records)."
    records, context = found
    keys = list(dict.fromkeys(k for r in records for k, v in r.items() if _scalar(v)))
    varying = [k for k in keys if len({json.dumps(r.get(k)) for r in records}) > 1]
    columns = [k for k in table.columns if k in keys] or varying
    common = {**context, **{k: records[0].get(k) for k in keys if k not in varying and k not in columns}}
    lines = [markdown_row(columns), "|" + " --- |" * len(columns)]
    lines += [markdown_row(_value(r.get(k)) for k in columns) for r in records]
    shared = ", ".join(f"`{k}` {_value(v)}" for k, v in common.items())
    summary = f"{len(records)} records{how}." + (f" Common to all: {shared}." if shared else "")
    return summary + "\n\n" + "\n".join(lines)


def _value(value: Any) -> str:
    """A record's field as table text: thousands separated, floats to four significant digits."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:,.4g}" if abs(value) < 1000 else f"{value:,.0f}"
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}" if abs(value) >= 10000 else str(value)
    return str(value)
