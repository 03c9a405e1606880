"""Learner benchmark: updates/s and replayed transitions/s of each algorithm's ``update()``, written as JSON.

    python -m benchmarks.bench_learner [--algos sac,td3,ddpg,dreamerv3,dreamerv3_small] [--beams 10,360]
                                         [--threads 2] [--min-time 10] [--out results/bench_learner.json]

Each record builds the algorithm exactly as ``tb3nav-train`` does (same Hydra config, shapes from the env's specs),
fills its replay buffer with a random rollout of the batched env, then times ``update(replay.sample())`` after two
warm-up updates. ``transitions_per_update`` is the number of replayed transitions in one sampled batch
(``batch_size`` for SAC/TD3/DDPG, ``batch_size x seq_len`` for DreamerV3). The machine's load average is recorded
with every record, because these 2-core machines are shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

# Before torch loads libgomp, as the recipes do (tb3nav/recipes/__init__.py says why): idle OpenMP threads sleep
# instead of spinning, so a benchmark beside other processes does not wait on descheduled spinning threads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from hydra import compose, initialize_config_module  # noqa: E402

from tb3nav.platform.config import apply_algo_preset, register_configs, resolve_callable  # noqa: E402
from tb3nav.platform.loop import finish_env_stack, make_env_stack  # noqa: E402


def bench_one(
    algo_name: str, beams: int, *, min_time: float, min_updates: int, num_robots: int, preset: str | None = None
) -> dict:
    overrides = [f"algo={algo_name}", f"env.beams={beams}", "env.backend=tensor", f"env.num_robots={num_robots}"]
    if preset:
        overrides.append(f"train.algo_preset={preset}")
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    cfg = apply_algo_preset(cfg)
    env = make_env_stack(cfg.env, seed=0, num_robots=num_robots)
    try:
        algo = resolve_callable(cfg.algo.builder)(cfg.algo, env, torch.device("cpu"))
        env = finish_env_stack(env, algo)
        replay = algo.make_replay_buffer()
        # Enough random transitions for any sampler: DreamerV3 needs a full slice in every robot's stream.
        steps = max(256, 2 * int(getattr(cfg.algo, "seq_len", 64)))
        with torch.no_grad():
            replay.extend(env.rollout(steps, break_when_any_done=False))
        batch = replay.sample()
        for _ in range(2):
            algo.update(replay.sample())
        updates, start = 0, time.perf_counter()
        while updates < min_updates or time.perf_counter() - start < min_time:
            algo.update(replay.sample())
            updates += 1
        seconds = time.perf_counter() - start
        params = algo.num_parameters().get("total")
        sizes = {key: cfg.algo[key] for key in ("batch_size", "seq_len") if key in cfg.algo}
    finally:
        env.close()
    per_update = int(batch.numel())
    return {
        "algo": algo_name,
        "preset": preset,
        "beams": beams,
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "updates": updates,
        "seconds": round(seconds, 3),
        "s_per_update": round(seconds / updates, 5),
        "updates_per_s": round(updates / seconds, 3),
        "batch_shape": list(batch.shape),
        **sizes,
        "transitions_per_update": per_update,
        "replayed_transitions_per_s": round(per_update * updates / seconds, 1),
        "trainable_parameters": params,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default="sac,td3,ddpg,dreamerv3,dreamerv3_small")
    parser.add_argument("--beams", default="10,360")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--min-time", type=float, default=10.0, help="seconds of timed updates per record")
    parser.add_argument("--min-updates", type=int, default=3)
    parser.add_argument("--num-robots", type=int, default=8)
    parser.add_argument("--preset", default=None, help="an algo preset, e.g. debug (smoke runs)")
    parser.add_argument("--out", default="results/bench_learner.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    register_configs()
    records = []
    for name in args.algos.split(","):
        for beams in (int(b) for b in args.beams.split(",")):
            record = bench_one(name, beams, min_time=args.min_time, min_updates=args.min_updates,
                               num_robots=args.num_robots, preset=args.preset)
            print(json.dumps(record))
            records.append(record)
    # omp_wait_policy: libgomp's policy as torch loaded it (PASSIVE unless the caller set another)
    meta = {"torch": torch.__version__, "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([{**r, **meta} for r in records], indent=1) + "\n")
    print(f"wrote {len(records)} records to {out}")


if __name__ == "__main__":
    main()
