"""Benchmark the navigation env: robot-steps per second through TorchRL's ``step_and_maybe_reset``.

    python -m benchmarks.bench_env [--quick] [--baseline REV] [--out results/bench_env.json]

The grid (stage 4 unless said): PyBullet kinematic and dynamic at 10 and 360 beams for N = 1, 8, 32, 128; the tensor
backend at 10 and 360 beams for N = 32 ... 4096 on stages 4 and 6. Each record holds the median of ``--repeats``
timed windows (each at least ``--min-time`` s), the env's build time, the thread count, the load average and the
code commit measured. Only the env's public API is used (``make_env``, ``reset``, ``step_and_maybe_reset``,
``action_spec``), so the same measurement runs on another commit's code.

``--baseline REV`` checks ``REV`` out with ``git worktree add`` into a temporary folder and measures the issue's
speed cases (stage 4: PyBullet kinematic at N = 32, 10 and 360 beams; the tensor backend at N = 4096) in this tree
and in ``REV``'s, alternating case by case in fresh subprocesses (the other tree's ``tb3nav`` first on the import
path), and records both rates and their ratio. Each measurement runs in its own process, so nothing is shared.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the cases of the speed criteria, measured against ``--baseline``
BASELINE_CASES = [
    {"backend": "pybullet", "motion": "kinematic", "stage": "4", "beams": 10, "robots": 32},
    {"backend": "pybullet", "motion": "kinematic", "stage": "4", "beams": 360, "robots": 32},
    {"backend": "tensor", "motion": "kinematic", "stage": "4", "beams": 10, "robots": 4096},
    {"backend": "tensor", "motion": "kinematic", "stage": "4", "beams": 360, "robots": 4096},
]


def grid(quick: bool) -> list[dict]:
    """The cases of a full (or ``quick``) run."""
    robots = (1, 32) if quick else (1, 8, 32, 128)
    cases = [{"backend": "pybullet", "motion": motion, "stage": "4", "beams": beams, "robots": n}
             for motion in ("kinematic", "dynamic") for beams in (10, 360) for n in robots]
    tensor_robots = (32, 4096) if quick else (32, 256, 1024, 4096)
    cases += [{"backend": "tensor", "motion": "kinematic", "stage": stage, "beams": beams, "robots": n}
              for stage in ("4", "6") for beams in (10, 360) for n in tensor_robots]
    return cases


def measure(case: dict, min_time: float, repeats: int, seed: int = 0) -> dict:
    """Robot-steps per second of one case in this process (``tb3nav`` as found on the import path)."""
    import torch

    import tb3nav.envs
    from tb3nav.envs.nav_env import make_env

    started = time.perf_counter()
    env = make_env(stage=case["stage"], num_robots=case["robots"], beams=case["beams"], backend=case["backend"],
                   motion=case["motion"], seed=seed)
    build_s = time.perf_counter() - started
    # one torch.rand per step: the action spec's own rand() is harness cost, not the env's
    low, high = env.action_spec.space.low, env.action_spec.space.high
    generator = torch.Generator().manual_seed(seed)
    td = env.reset()
    windows = []
    for _ in range(repeats + 1):  # the first window warms up and is dropped
        steps, start = 0, time.perf_counter()
        while True:
            action = torch.rand(low.shape, generator=generator).mul_(high - low).add_(low)
            _, td = env.step_and_maybe_reset(td.set("action", action))
            steps += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_time and steps >= 3:
                break
        windows.append(steps * case["robots"] / elapsed)
    env.close()
    return {**case, "robot_steps_per_s": round(statistics.median(windows[1:]), 1),
            "windows": [round(w, 1) for w in windows[1:]], "build_s": round(build_s, 3),
            "threads": torch.get_num_threads(), "load_average": list(os.getloadavg()),
            "envs_path": str(Path(tb3nav.envs.__file__).parent)}


def _git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True, check=True).stdout.strip()


def code_commit(tree: Path = ROOT) -> str | None:
    """``tree``'s commit, ``+dirty`` with uncommitted changes to tracked files; None outside a git checkout."""
    try:
        commit = _git("rev-parse", "--short", "HEAD", cwd=tree)
        dirty = _git("status", "--porcelain", "--untracked-files=no", cwd=tree)
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{commit}+dirty" if dirty else commit


def import_root(tree: Path, into: Path) -> Path:
    """A folder holding ``tb3nav`` assembled from ``tree``'s pyproject ``package-dir`` mapping (symlinks), to put
    first on ``PYTHONPATH`` so that ``import tb3nav`` reads ``tree``'s code instead of the installed one."""
    mapping = tomllib.loads((tree / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    package = into / "tb3nav"
    package.mkdir(parents=True)
    for entry in (tree / mapping["tb3nav"]).iterdir():
        (package / entry.name).symlink_to(entry)
    for name, folder in mapping.items():
        if name != "tb3nav":
            (package / name.removeprefix("tb3nav.")).symlink_to(tree / folder)
    return into


def _measure_in_subprocess(case: dict, args, python_path: Path) -> dict:
    """:func:`measure` of ``case`` in a fresh interpreter, with ``python_path`` first on the import path."""
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    env["PYTHONPATH"] = os.pathsep.join([str(python_path), *filter(None, [env.get("PYTHONPATH")])])
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(case),
               "--min-time", str(args.min_time), "--repeats", str(args.repeats), "--threads", str(args.threads)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(f"bench_env worker failed for {case}: {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def against_baseline(args) -> dict:
    """This tree and ``args.baseline``'s, case by case, back to back (see the module docstring)."""
    temp = Path(tempfile.mkdtemp(prefix="bench_env_baseline_"))
    tree = temp / "tree"
    _git("worktree", "add", "--detach", str(tree), args.baseline)
    try:
        this_path, baseline_path = import_root(ROOT, temp / "this"), import_root(tree, temp / "baseline")
        records = []
        for case in BASELINE_CASES:
            now = _measure_in_subprocess(case, args, this_path)
            then = _measure_in_subprocess(case, args, baseline_path)
            records.append({**case, "robot_steps_per_s": now["robot_steps_per_s"],
                            "baseline_robot_steps_per_s": then["robot_steps_per_s"],
                            "ratio_to_baseline": round(now["robot_steps_per_s"] / then["robot_steps_per_s"], 3),
                            "this_tree": now, "baseline": then})
            print(json.dumps({k: records[-1][k] for k in (*case, "robot_steps_per_s", "baseline_robot_steps_per_s",
                                                          "ratio_to_baseline")}), flush=True)
        return {"baseline_commit": code_commit(tree), "records": records}
    finally:
        _git("worktree", "remove", "--force", str(tree))
        shutil.rmtree(temp, ignore_errors=True)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smaller grid")
    parser.add_argument("--baseline", metavar="REV", help="measure the speed cases against this git revision")
    parser.add_argument("--min-time", type=float, default=2.0, help="seconds of each timed window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per case (the median is reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (OMP_NUM_THREADS)")
    parser.add_argument("--out", default="results/bench_env.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # one case as JSON: print its record (subprocesses)
    args = parser.parse_args(argv)
    for name in ("min_time", "repeats", "threads"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')}: must be > 0, got {getattr(args, name)}")
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        record = measure(json.loads(args.worker), args.min_time, args.repeats)
        print(json.dumps(record))
        return record
    result = {"command": " ".join(["python -m benchmarks.bench_env", *(argv if argv is not None else sys.argv[1:])]),
              "code_commit": code_commit(), "started": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "cpu_count": os.cpu_count()}
    if args.baseline:
        result.update(against_baseline(args))
    else:
        result["records"] = []
        with tempfile.TemporaryDirectory(prefix="bench_env_") as temp:
            path = import_root(ROOT, Path(temp))
            for case in grid(args.quick):
                result["records"].append(_measure_in_subprocess(case, args, path))
                print(json.dumps({k: result["records"][-1][k] for k in (*case, "robot_steps_per_s")}), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
