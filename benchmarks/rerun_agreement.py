"""Does a cell trained again on later code repeat its result? For every results folder, each earlier committed
version of it that other code made (its ``eval.json``'s ``code_commit``) with the same config is set beside the
folder's version at ``HEAD``: the per-episode ``eval.csv`` byte for byte, and the success rates. Writes
``results/rerun_agreement.json``, one record per such pair; exits 1 where a pair's evaluations differ.

    python -m benchmarks.rerun_agreement            # make rerun-agreement

Earlier versions come from git history (``git log`` of each ``eval.json``), newest first, one per code commit. Two
configs are the same when their ``config.yaml`` agree on every key that the config hash covers; a pair whose
configs differ (e.g. a preset changed between the runs) or whose final evaluations came at other env steps (a
budget raised later: the budget is outside the hash) is counted in ``not_comparable`` and not compared. A chain link's
record says whether both runs started from the same checkpoint file (``same_start``: its sha256).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterator

import yaml

from tb3nav.platform.benchmark_page import dotted_keys
from tb3nav.platform.config import HASH_EXCLUDED_KEYS

ROOT = Path(__file__).resolve().parents[1]
#: The code whose change marks a result stale (the report's rule).
CODE_DIRS = ("envs", "modules", "platform")


def git(*args: str, repo: Path = ROOT) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout


def show(commit: str, path: str, repo: Path = ROOT) -> str | None:
    """The file ``path`` at ``commit``, ``None`` where that commit lacks it."""
    done = subprocess.run(["git", "-C", str(repo), "show", f"{commit}:{path}"], capture_output=True, text=True)
    return done.stdout if done.returncode == 0 else None


def code_files_changed(old: str, new: str, repo: Path = ROOT) -> int:
    """How many files under :data:`CODE_DIRS` differ between two code commits."""
    return len(git("diff", "--name-only", old, new, "--", *CODE_DIRS, repo=repo).split())


def config_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The dotted keys, among those the config hash covers, where two run configs differ."""
    a, b = dotted_keys(old), dotted_keys(new)
    return sorted(key for key in a.keys() | b.keys() if a.get(key) != b.get(key)
                  and not any(key == x or key.startswith(x + ".") for x in HASH_EXCLUDED_KEYS))


def earlier_versions(folder: str, repo: Path = ROOT) -> Iterator[tuple[str, dict[str, Any]]]:
    """(commit, eval.json) of each earlier committed version of ``folder``, newest first, one per code commit, the
    code commit of ``HEAD``'s version left out."""
    current = json.loads(show("HEAD", f"{folder}/eval.json", repo) or "{}").get("code_commit")
    seen = {current}
    for commit in git("log", "--format=%H", "HEAD", "--", f"{folder}/eval.json", repo=repo).split()[1:]:
        text = show(commit, f"{folder}/eval.json", repo)
        summary = json.loads(text) if text else {}
        code = summary.get("code_commit")
        if code and code not in seen:
            seen.add(code)
            yield commit, summary


def _start(summary: dict[str, Any]) -> str | None:
    """The sha256 of the checkpoint a run started from (``train.init_from``), ``None`` for a fresh start."""
    return (summary.get("init_from") or {}).get("sha256")


def pairs(results: str = "results", repo: Path = ROOT) -> tuple[list[dict[str, Any]], int]:
    """The compared pairs of every folder under ``results``, and the number left out (another config or budget)."""
    records, not_comparable = [], 0
    folders = sorted({str(Path(p).parent) for p in git("ls-files", f"{results}/*/*/eval.csv", repo=repo).split()})
    for folder in folders:
        new_summary = json.loads(show("HEAD", f"{folder}/eval.json", repo) or "{}")
        new_config = yaml.safe_load(show("HEAD", f"{folder}/config.yaml", repo) or "{}")
        new_csv = show("HEAD", f"{folder}/eval.csv", repo)
        for commit, old_summary in earlier_versions(folder, repo):
            old_config = yaml.safe_load(show(commit, f"{folder}/config.yaml", repo) or "{}")
            old_csv = show(commit, f"{folder}/eval.csv", repo)
            if (old_csv is None or config_differences(old_config, new_config)
                    or old_summary.get("env_steps") != new_summary.get("env_steps")):
                not_comparable += 1
                continue
            records.append({
                "folder": folder.removeprefix(f"{results}/"),
                "old_code_commit": old_summary["code_commit"][:7], "new_code_commit": new_summary["code_commit"][:7],
                "code_files_changed": code_files_changed(old_summary["code_commit"], new_summary["code_commit"], repo),
                "old_success": old_summary["success_rate"], "new_success": new_summary["success_rate"],
                "env_steps": new_summary["env_steps"], "episodes": new_summary.get("episodes"),
                "same_start": _start(old_summary) == _start(new_summary), "eval_csv_identical": old_csv == new_csv,
            })
    return records, not_comparable


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default="results", help="the results tree, relative to the repository")
    parser.add_argument("--out", default=None, help="default: <results>/rerun_agreement.json")
    args = parser.parse_args(argv)
    records, not_comparable = pairs(args.results)
    identical = sum(r["eval_csv_identical"] for r in records)
    report = {"command": "python -m benchmarks.rerun_agreement", "head": git("rev-parse", "--short", "HEAD").strip(),
              "pairs": len(records), "identical": identical, "not_comparable": not_comparable, "records": records}
    out = Path(args.out or ROOT / args.results / "rerun_agreement.json")
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"{identical} of {len(records)} reruns repeat their per-episode evaluation byte for byte "
          f"({not_comparable} earlier versions had another config or budget); {out}")
    return 0 if identical == len(records) else 1


if __name__ == "__main__":
    sys.exit(main())
