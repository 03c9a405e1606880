"""Learner benchmark: updates/s, replayed transitions/s and the matrix-product limit of each algorithm's
``update()``, with Stable-Baselines3's same-sized update as the reference, written as JSON.

    python -m benchmarks.bench_learner [--algos sac,td3,ddpg,dreamerv3,dreamerv3_small] [--beams 10,360]
                                         [--threads auto|N[,M]] [--min-time 10] [--quick] [--no-sb3]
                                         [--set algo.compile_losses=false] [--out results/bench_learner.json]

Each record, one per (algo, preset, beams, threads), builds the algorithm exactly as ``tb3nav-train`` does (same
Hydra config, shapes from the env's specs), fills its replay buffer with a random rollout of the batched env, then
times ``update(replay.sample())`` after two warm-up updates (``warmup_s``: a compile, where one is on, happens
there). ``transitions_per_update`` is the number of replayed transitions in one sampled batch (``batch_size`` for
SAC/TD3/DDPG, ``batch_size x seq_len`` for DreamerV3).

The limit: ``flops_per_update`` is what ``torch.profiler`` (``with_flops=True``) counts for the matrix products
(:data:`MATMUL_OPS`) of one update; ``sgemm_gflops`` is the faster of ``torch.mm`` at :data:`SGEMM_SIZES` (the
model-free networks' hidden layer, 128 x 400 by 400 x 300, and 2048-square matrices), measured in the same process
with the record's thread count; ``roofline_s = flops_per_update / sgemm_gflops`` and ``roofline_ratio =
s_per_update / roofline_s``. For SAC, TD3 and DDPG, ``sb3_updates_per_s`` is Stable-Baselines3's own update
(``train(gradient_steps=..., batch_size=...)``, benchmarks/sb3_reference.py) with the same networks, batch and
observation/action sizes, and ``vs_sb3 = updates_per_s / sb3_updates_per_s``.

These 2-core machines are shared, so the timed loop interleaves blocks of tb3nav updates, SB3 updates and the
sgemm measurement, and ``cpu_s_per_update``, ``cpu_roofline_ratio`` and ``cpu_vs_sb3`` repeat the figures in
process CPU time (all threads), which other processes on the machine disturb far less than the wall clock. The
machine's load average is recorded with every record.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

# Before torch loads libgomp, as the recipes do (tb3nav/recipes/__init__.py says why): idle OpenMP threads sleep
# instead of spinning, so a benchmark beside other processes does not wait on descheduled spinning threads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from hydra import compose, initialize_config_module  # noqa: E402

from tb3nav.platform.config import apply_algo_preset, register_configs, resolve_callable  # noqa: E402
from tb3nav.platform.loop import finish_env_stack, make_env_stack  # noqa: E402


#: the profiler events that are matrix products (``aten::matmul`` and ``aten::linear`` call these; the profiler's
#: elementwise ``mul`` / ``add`` counts are left out)
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::convolution")
#: (m, k, n) of the ``torch.mm`` measurements behind ``sgemm_gflops``
SGEMM_SIZES = ((128, 400, 300), (2048, 2048, 2048))
MODEL_FREE = ("sac", "td3", "ddpg")
#: updates per interleaved block (DreamerV3's take seconds each: one per block); a multiple of TD3's actor delay
BLOCK = {"model_free": 20, "dreamer": 1}


def matmul_flops(update, batch, updates: int = 1) -> int:
    """FLOP of the matrix products of one ``update(batch)``, as the torch profiler counts them: the mean over
    ``updates`` consecutive updates (TD3's actor and targets move every ``actor_delay``-th update)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], with_flops=True) as prof:
        for _ in range(updates):
            update(batch)
    return int(sum(e.flops for e in prof.key_averages() if e.key in MATMUL_OPS and e.flops)) // updates


def sgemm_rates(seconds: float = 0.2) -> dict[str, tuple[float, float]]:
    """(wall-clock, process-CPU-time) GFLOP/s of ``torch.mm`` at each of :data:`SGEMM_SIZES` with the current thread
    count (at least ``seconds`` and one call per size)."""
    rates = {}
    for m, k, n in SGEMM_SIZES:
        a, b = torch.randn(m, k), torch.randn(k, n)
        torch.mm(a, b)
        calls, start, cpu = 0, time.perf_counter(), time.process_time()
        while calls < 1 or time.perf_counter() - start < seconds:
            torch.mm(a, b)
            calls += 1
        flop = 2 * m * k * n * calls / 1e9
        rates[f"{m}x{k}@{k}x{n}"] = (flop / (time.perf_counter() - start), flop / (time.process_time() - cpu))
    return rates


def _timed(fn) -> tuple[float, float]:
    """(wall-clock, process CPU) seconds of ``fn()``."""
    start, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - start, time.process_time() - cpu


def _sb3_learner(algo_name: str, cfg, algo):
    from benchmarks.sb3_reference import make_sb3_learner

    spec = algo.action_spec
    return make_sb3_learner(algo_name, cfg.algo, algo.observation_dim, spec.space.low.cpu().numpy(),
                            spec.space.high.cpu().numpy())


def build_learners(
    algo_name: str, beams: int, *, num_robots: int, preset: str | None = None, extra: tuple[str, ...] = (),
    copies: int = 1,
):
    """``(cfg, learners, replay)``: ``copies`` instances of the algorithm, built exactly as ``tb3nav-train`` builds
    it on the tensor backend (the copies share the first one's weights), and the first one's replay buffer filled
    with a random rollout of the batched env. Call :func:`register_configs` first."""
    overrides = [f"algo={algo_name}", f"env.beams={beams}", "env.backend=tensor", f"env.num_robots={num_robots}",
                 *extra]
    if preset:
        overrides.append(f"train.algo_preset={preset}")
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    cfg = apply_algo_preset(cfg, overrides)
    env = make_env_stack(cfg.env, seed=0, num_robots=num_robots)
    try:
        build = resolve_callable(cfg.algo.builder)
        learners = [build(cfg.algo, env, torch.device("cpu")) for _ in range(copies)]
        for learner in learners[1:]:
            learner.load_state_dict(learners[0].state_dict())
        env = finish_env_stack(env, learners[0])
        replay = learners[0].make_replay_buffer()
        # Enough random transitions for any sampler: DreamerV3 needs a full slice in every robot's stream.
        steps = max(256, 2 * int(getattr(cfg.algo, "seq_len", 64)))
        with torch.no_grad():
            replay.extend(env.rollout(steps, break_when_any_done=False))
    finally:
        env.close()
    return cfg, learners, replay


def bench_one(
    algo_name: str, beams: int, *, min_time: float, min_updates: int, num_robots: int, preset: str | None = None,
    threads: int = 1, sb3: bool = True, extra: tuple[str, ...] = (),
) -> dict:
    torch.set_num_threads(threads)
    cfg, (algo,), replay = build_learners(algo_name, beams, num_robots=num_robots, preset=preset, extra=extra)
    batch = replay.sample()
    warmup_s = _timed(lambda: [algo.update(replay.sample()) for _ in range(2)])[0]
    flops = matmul_flops(algo.update, replay.sample(), updates=int(cfg.algo.get("actor_delay", 1)))
    sb3_train = _sb3_learner(algo_name, cfg, algo) if sb3 and algo_name in MODEL_FREE else None
    if sb3_train is not None:
        sb3_train(2)  # warm-up
    block = BLOCK["model_free" if algo_name in MODEL_FREE else "dreamer"]
    updates, sb3_updates, rates = 0, 0, []
    clocks, sb3_clocks = torch.zeros(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)  # (wall, CPU) s
    # Interleaved blocks: tb3nav, SB3, sgemm, so load changes hit all three alike.
    while updates < min_updates or clocks[0] < min_time:
        clocks += torch.tensor(_timed(lambda: [algo.update(replay.sample()) for _ in range(block)]))
        updates += block
        if sb3_train is not None:
            sb3_clocks += torch.tensor(_timed(lambda: sb3_train(block)))
            sb3_updates += block
        rates.append(sgemm_rates(seconds=0.05 if min_time > 0 else 0.0))
    by_size = {key: round(sorted(r[key][0] for r in rates)[len(rates) // 2], 2) for key in rates[0]}
    cpu_sgemm = max(sorted(r[key][1] for r in rates)[len(rates) // 2] for key in rates[0])
    sgemm = max(by_size.values())
    seconds, cpu_seconds = clocks.tolist()
    s_per_update, cpu_s_per_update = seconds / updates, cpu_seconds / updates
    roofline_s = flops / (sgemm * 1e9)
    per_update = int(batch.numel())
    record = {
        "algo": algo_name,
        "preset": preset,
        "overrides": list(extra),
        "beams": beams,
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "updates": updates,
        "seconds": round(seconds, 3),
        "warmup_s": round(warmup_s, 2),
        "s_per_update": round(s_per_update, 5),
        "updates_per_s": round(updates / seconds, 3),
        "batch_shape": list(batch.shape),
        **{key: cfg.algo[key] for key in ("batch_size", "seq_len") if key in cfg.algo},
        "transitions_per_update": per_update,
        "replayed_transitions_per_s": round(per_update * updates / seconds, 1),
        "trainable_parameters": algo.num_parameters().get("total"),
        "flops_per_update": flops,
        "sgemm_gflops": sgemm,
        "sgemm_gflops_by_size": by_size,
        "roofline_s": float(f"{roofline_s:.4g}"),
        "roofline_ratio": round(s_per_update / roofline_s, 3) if flops else None,
        "cpu_s_per_update": round(cpu_s_per_update, 5),
        "cpu_roofline_ratio": round(cpu_s_per_update / (flops / (cpu_sgemm * 1e9)), 3) if flops else None,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if sb3_train is not None:
        sb3_rate = sb3_updates / float(sb3_clocks[0])
        record.update({"sb3_updates_per_s": round(sb3_rate, 3), "vs_sb3": round(updates / seconds / sb3_rate, 3),
                       "cpu_vs_sb3": round(float(sb3_clocks[1]) / sb3_updates / cpu_s_per_update, 3)})
    return record


def record_threads(algo_name: str, threads: str) -> list[int]:
    """``auto``: one thread for SAC/TD3/DDPG, two for DreamerV3 (the issue's settings); else the listed counts."""
    if threads == "auto":
        return [1] if algo_name in MODEL_FREE else [2]
    return [int(t) for t in threads.split(",")]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default="sac,td3,ddpg,dreamerv3,dreamerv3_small")
    parser.add_argument("--beams", default="10,360")
    parser.add_argument("--threads", default="auto", help="torch intra-op threads: auto, N or a list N,M")
    parser.add_argument("--min-time", type=float, default=10.0, help="seconds of timed updates per record")
    parser.add_argument("--min-updates", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2 s per record instead of --min-time")
    parser.add_argument("--no-sb3", action="store_true", help="skip the Stable-Baselines3 reference")
    parser.add_argument("--num-robots", type=int, default=8)
    parser.add_argument("--preset", default=None, help="an algo preset, e.g. debug (smoke runs)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a Hydra override for every record, e.g. algo.compile_losses=false (repeatable)")
    parser.add_argument("--out", default="results/bench_learner.json")
    args = parser.parse_args(argv)
    if not args.no_sb3 and importlib.util.find_spec("stable_baselines3") is None:
        sys.stderr.write("error: stable-baselines3: not installed (the vs_sb3 reference needs it); "
                         "pip install -e '.[bench]', or pass --no-sb3\n")
        raise SystemExit(2)
    min_time = 2.0 if args.quick else args.min_time
    register_configs()
    records = []
    for name in args.algos.split(","):
        for beams in (int(b) for b in args.beams.split(",")):
            for threads in record_threads(name, args.threads):
                record = bench_one(name, beams, min_time=min_time, min_updates=args.min_updates,
                                   num_robots=args.num_robots, preset=args.preset, threads=threads,
                                   sb3=not args.no_sb3, extra=tuple(args.set))
                print(json.dumps(record), flush=True)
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
