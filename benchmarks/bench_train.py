"""End-to-end training speed: short ``tb3nav-train`` runs of config variants, back to back -> results/bench_train.json.

    python -m benchmarks.bench_train                                   # dreamerv3_small, stage 1, 360 beams
    python -m benchmarks.bench_train --env-steps 3000 --repeats 2 \\
        --variant eager=algo.compile_losses=false --variant compiled=algo.compile_losses=true

Each repeat trains every variant once, in turn (eager, compiled, eager, compiled, ...), each in a fresh process and
a fresh run directory: the same seed, the same env steps, no periodic evaluation and a final one of
``--eval-episodes`` episodes. A record per run: the process's wall clock (start-up, compile and evaluation included)
and the loop's own ``time/env_steps_per_s`` and ``time/updates_per_s`` (the last logged row of ``metrics.jsonl``).
The summary gives each variant's median and its ratio to the first variant's, measured in the same invocation (these
machines drift: compare ratios, not figures from different days). The Inductor cache
(:mod:`tb3nav.modules.compiled`) is whatever the machine holds: ``--cold-cache`` points every run at an empty one,
so each compiled run pays its full compile.

Measured on a quiet machine only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_env import code_commit
from tb3nav.platform.metrics import read_jsonl

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "bench_train.json"
DEFAULT_VARIANTS = ("eager=algo.compile_losses=false", "compiled=algo.compile_losses=true")


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``name=override[,override...]`` -> (name, overrides); overrides are Hydra ``key=value`` strings."""
    name, sep, overrides = text.partition("=")
    if not sep or not name or not overrides:
        raise argparse.ArgumentTypeError(f"--variant: expected NAME=KEY=VALUE[,KEY=VALUE...], got {text!r}")
    return name, overrides.split(",")


def train_once(common: list[str], overrides: list[str], workdir: Path, cache_dir: Path | None) -> dict:
    """One ``tb3nav-train`` process in ``workdir``: its wall clock, ``eval.json``'s loop wall clock and env steps,
    and the loop's last logged rates from ``metrics.jsonl``."""
    env = {**os.environ, "WANDB_MODE": "disabled"}
    if cache_dir is not None:
        env["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir)
    command = [sys.executable, "-m", "tb3nav.recipes.train", *common, *overrides, f"run_dir={workdir}",
               "hydra.run.dir=" + str(workdir / "hydra")]
    start = time.perf_counter()
    out = subprocess.run(command, capture_output=True, text=True, env=env)
    wall_s = time.perf_counter() - start
    if out.returncode != 0:
        raise SystemExit(f"error: bench_train: {' '.join(overrides)} failed:\n{out.stderr[-2000:]}")
    result = json.loads((workdir / "eval.json").read_text())
    # the loop's running figures, last logged
    timing = [row for row in read_jsonl(workdir / "metrics.jsonl") if "time/env_steps_per_s" in row][-1]
    return {"wall_s": round(wall_s, 2), "loop_wall_s": round(result["wall_clock_s"], 2),
            "env_steps": result["env_steps"], "env_steps_per_s": round(timing["time/env_steps_per_s"], 3),
            "updates_per_s": round(timing["time/updates_per_s"], 4)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="dreamerv3_small")
    parser.add_argument("--stage", default="1")
    parser.add_argument("--beams", type=int, default=360)
    parser.add_argument("--env-steps", type=int, default=3000, help="train.total_env_steps of each run")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="train.threads of each run")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--variant", action="append", type=parse_variant, default=None,
                        help="NAME=KEY=VALUE[,KEY=VALUE...]; repeat it; the first is the baseline")
    parser.add_argument("--set", action="append", default=[], help="an override for every variant (repeatable)")
    parser.add_argument("--cold-cache", action="store_true", help="an empty Inductor cache for every run")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    variants = args.variant or [parse_variant(v) for v in DEFAULT_VARIANTS]
    common = [f"algo={args.algo}", f"env=stage{args.stage}", f"env.beams={args.beams}",
              f"train.total_env_steps={args.env_steps}", "train.eval_every=0",
              f"train.eval_episodes={args.eval_episodes}", f"train.threads={args.threads}", "logger=files",
              "logger.progress_bar=false", *args.set]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for name, overrides in variants:
                workdir = Path(tmp) / f"{name}-{repeat}"
                cache = Path(tmp) / f"cache-{name}-{repeat}" if args.cold_cache else None
                record = {"variant": name, "repeat": repeat, **train_once(common, overrides, workdir, cache)}
                runs.append(record)
                print(json.dumps(record), flush=True)
    summary = {}
    for name, _ in variants:
        mine = [r for r in runs if r["variant"] == name]
        summary[name] = {key: statistics.median(r[key] for r in mine)
                         for key in ("wall_s", "env_steps_per_s", "updates_per_s")}
    base = summary[variants[0][0]]
    for name, figures in summary.items():
        figures["env_steps_per_s_vs_first"] = round(figures["env_steps_per_s"] / base["env_steps_per_s"], 3)
        figures["wall_s_first_over_this"] = round(base["wall_s"] / figures["wall_s"], 3)
    result = {"benchmark": "end-to-end tb3nav-train runs, variants interleaved", "common_overrides": common,
              "variants": {name: overrides for name, overrides in variants}, "cold_cache": args.cold_cache,
              "runs": runs, "summary": summary, "code_commit": code_commit(),
              "cpu_count": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
