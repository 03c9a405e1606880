"""Every user-error case of issue 17 (a bad config value, a bad checkpoint, a path, a permission, a lock, Hydra's
own errors) run as the real command line in a temporary directory: its exit status, its stderr, and whether any
file under that directory was created, removed or changed (a snapshot of paths, sizes, mtimes and hashes before
and after). Writes ``results/error_cases.json``; exits 1 if a case is not one line with status 2 or wrote anything.

    python -m benchmarks.error_cases            # make error-cases

The read-only runs directory and the immutable run directory need root and ``chattr`` (a chmod does not stop
root); without them those cases are recorded as skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

ROOT = Path(__file__).resolve().parents[1]
#: The finished run every case starts from (TD3 debug, tiny budget), and the base of the train commands.
TRAIN = ["train", "algo=td3", "experiment=debug", "logger=files"]
FINISHED = ["train.total_env_steps=96", "train.eval_every=0", "train.checkpoint_every=64", "train.eval_episodes=2"]


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under ``root`` with its size, mtime and content hash (``"dir"`` for a directory)."""
    if not root.exists():
        return {}
    out = {}
    for path in sorted(root.rglob("*")):
        info = path.stat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
        out[str(path.relative_to(root))] = (info.st_size, info.st_mtime_ns, digest)
    return out


def snapshot_changes(before: dict[str, tuple], after: dict[str, tuple]) -> dict[str, list[str]]:
    """The paths created, removed and changed between two :func:`snapshot` s."""
    return {"created": sorted(after.keys() - before.keys()), "removed": sorted(before.keys() - after.keys()),
            "changed": sorted(key for key in before.keys() & after.keys() if before[key] != after[key])}


def immutable_flag_works(path: Path) -> bool:
    """Whether ``chattr +i`` can make ``path`` immutable here (root, chattr, a file system with the flag)."""
    if os.geteuid() != 0 or shutil.which("chattr") is None:
        return False
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
        return False
    subprocess.run(["chattr", "-i", str(path)], check=True)
    return True


@contextmanager
def immutable(*paths: Path) -> Iterator[None]:
    subprocess.run(["chattr", "+i", *map(str, paths)], check=True)
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", *map(str, paths)], check=True)


@contextmanager
def locked_by_another_process(run_dir: Path) -> Iterator[int]:
    """A separate process holding the run directory's exclusive lock (as a running ``tb3nav-train`` does); its pid."""
    from tb3nav.platform.rundir import LOCK_NAME

    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time\n"
                               f"f = open({str(run_dir / LOCK_NAME)!r}, 'a')\n"
                               f"fcntl.flock(f.fileno(), fcntl.LOCK_EX)\nprint('held', flush=True)\ntime.sleep(600)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()


def cli_env() -> dict[str, str]:
    return {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "RL_WARNINGS": "0"}


def cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``python -m tb3nav.recipes.<args[0]> args[1:]`` in ``cwd``."""
    return subprocess.run([sys.executable, "-m", f"tb3nav.recipes.{args[0]}", *args[1:]], cwd=cwd, env=cli_env(),
                          capture_output=True, text=True, timeout=900)


@dataclass
class Case:
    """One user error: ``args(work, run)`` is the command line (``work``: the temporary directory and cwd, ``run``:
    a copy of a finished TD3 run inside it); ``around(work, run)`` an optional context set up around the command
    (after the snapshot is taken: a lock holder, an immutable flag)."""

    name: str
    args: Callable[[Path, Path], list[str]]
    prepare: Callable[[Path, Path], None] | None = None
    around: Callable[[Path, Path], object] | None = None
    needs_chattr: bool = False


def _truncate(run: Path) -> None:
    last = run / "last.pt"
    last.write_bytes(last.read_bytes()[:5000])


def _buffer(run: Path) -> Path:
    return next(run.glob("replay_buffer-*.pt"))


CASES = [
    Case("env.stage=7", lambda work, run: [*TRAIN, "env.stage=7"]),
    Case("env.beams=-3", lambda work, run: [*TRAIN, "env.beams=-3"]),
    Case("train.total_env_steps=-1 in a finished run's dir",
         lambda work, run: [*TRAIN, f"run_dir={run}", "train.total_env_steps=-1"]),
    Case("a truncated last.pt (train resumes it)", lambda work, run: [*TRAIN, f"run_dir={run}"],
         prepare=lambda work, run: _truncate(run)),
    Case("a truncated last.pt (evaluate)", lambda work, run: ["evaluate", f"checkpoint={run / 'last.pt'}"],
         prepare=lambda work, run: _truncate(run)),
    Case("another algorithm's checkpoint", lambda work, run: [*TRAIN, "algo=sac", f"run_dir={run}"]),
    Case("a missing checkpoint path", lambda work, run: ["evaluate", f"checkpoint={run / 'nope.pt'}"]),
    Case("a replay_buffer file given as checkpoint", lambda work, run: ["evaluate", f"checkpoint={_buffer(run)}"]),
    Case("a read-only runs dir", lambda work, run: [*TRAIN, f"runs_root={work / 'readonly'}"],
         prepare=lambda work, run: (work / "readonly").mkdir(), around=lambda work, run: immutable(work / "readonly"),
         needs_chattr=True),
    Case("an immutable run dir", lambda work, run: [*TRAIN, f"run_dir={run}"],
         around=lambda work, run: immutable(run), needs_chattr=True),
    Case("a run dir in use by another process", lambda work, run: [*TRAIN, f"run_dir={run}",
                                                                   "train.total_env_steps=128"],
         around=lambda work, run: locked_by_another_process(run)),
    Case("algo=ppo", lambda work, run: [*TRAIN, "algo=ppo"]),
    Case("env.beamz=10", lambda work, run: [*TRAIN, "env.beamz=10"]),
]


def run_case(case: Case, finished: Path, chattr: bool) -> dict:
    """Run ``case`` in a fresh temporary directory holding a copy of ``finished``; its record."""
    with tempfile.TemporaryDirectory(prefix="tb3nav-error-") as folder:
        work = Path(folder)
        run = work / "runs" / "td3"
        shutil.copytree(finished, run)
        if case.prepare is not None:
            case.prepare(work, run)
        args = case.args(work, run)
        command = shlex.join(["python", "-m", f"tb3nav.recipes.{args[0]}", *args[1:]])
        record = {"case": case.name, "command": command.replace(str(work), "$WORK")}
        if case.needs_chattr and not chattr:
            return {**record, "skipped": "needs root and chattr +i (a chmod does not stop root)"}
        with case.around(work, run) if case.around is not None else _nothing():
            before = snapshot(work)
            started = time.monotonic()
            done = cli(args, work)
            seconds = time.monotonic() - started
            after = snapshot(work)
        lines = done.stderr.strip().splitlines()
        changes = snapshot_changes(before, after)
        return {**record, "exit_status": done.returncode, "stderr_lines": len(lines),
                "stderr": done.stderr.strip().replace(str(work), "$WORK"), "files_written": changes,
                "wrote_nothing": not any(changes.values()),
                "one_line_exit_2": done.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "),
                "seconds": round(seconds, 1)}


@contextmanager
def _nothing() -> Iterator[None]:
    yield


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "error_cases.json")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tb3nav-error-finished-") as folder:
        finished = Path(folder) / "td3"
        done = cli([*TRAIN, f"run_dir={finished}", *FINISHED], Path(folder))
        if done.returncode != 0:
            raise RuntimeError(f"the finished run failed: {done.stderr[-3000:]}")
        chattr = immutable_flag_works(Path(folder))
        records = [run_case(case, finished, chattr) for case in CASES]
    failed = [r["case"] for r in records if "skipped" not in r and not (r["one_line_exit_2"] and r["wrote_nothing"])]
    report = {"cases": records, "failed": failed, "skipped": [r["case"] for r in records if "skipped" in r]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    for r in records:
        if "skipped" in r:
            print(f"{r['case']}: skipped ({r['skipped']})")
        else:
            print(f"{r['case']}: exit {r['exit_status']}, {r['stderr_lines']} stderr line(s), "
                  f"wrote {'nothing' if r['wrote_nothing'] else r['files_written']}\n    $ {r['command']}\n"
                  f"    {r['stderr']}")
    print(f"failed: {failed or 'none'}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
