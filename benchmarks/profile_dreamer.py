"""Where the time of one DreamerV3 ``update()`` goes, piece by piece, and what compiling its networks buys, as JSON.

    python -m benchmarks.profile_dreamer [--algo dreamerv3_small] [--beams 360] [--threads 1,2] [--updates 4]
                                         [--compiled-networks] [--out results/profile_dreamer.json]

One record per thread count (a list in the JSON file).

``pieces_cpu_s``: process CPU seconds per update (mean over ``--updates`` fresh replay samples) of the pieces that
TorchRL's ``DreamerV3Loss.forward`` composes, timed by forward hooks on the loss modules and step hooks on the
optimiser during ordinary ``update()`` calls:

- ``model_loss``: the world-model loss forward (encoder, posterior rollout, decoder, reward and continuation heads);
- ``actor_loss``: the actor loss forward (the imagination rollout through the prior and the actor, the critic and
  the heads on the imagined states, the lambda-returns);
- ``value_loss``: the value loss forward on the imagined trajectories;
- ``rest_of_loss``: the rest of ``DreamerV3Loss.forward`` (the replay value loss, the result tensordict);
- ``zero_grad_and_backward``: from the loss's return to the optimiser step (the stepper's sum, ``zero_grad``, the
  backward of every term);
- ``optimizer_step``: ``DreamerV3Optimizer.step`` (LaProp and adaptive gradient clipping);
- ``rest_of_update``: the slow-critic update, the sample's preparation and the metrics.

``top_ops``: the torch profiler's ATen ops by self CPU time over one update, with ``matmul_share`` (the share of
the matrix products, :data:`benchmarks.bench_learner.MATMUL_OPS`) and ``aten_calls``.

``compiled_networks`` (``--compiled-networks``): a second copy with the same weights whose networks (the module of
every ``TensorDictModule`` the loss holds, each ``nn.Module.compile``-d in place; Inductor with ``fallback_random``,
the cache of :mod:`tb3nav.modules.compiled`) update on the same samples, interleaved with the eager copy:
``cpu_ratio`` is eager over compiled process CPU time per update; ``compile_wall_s`` the compiled copy's first
two updates; ``first_update_max_rel_diff`` the largest relative difference of a scalar metric between the two
copies' first update (same weights, same sample, same seed).

Measured on a quiet machine only: the figures are CPU times of a 2-core machine, which other processes inflate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

# Before torch loads libgomp (benchmarks/bench_learner.py says why).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from benchmarks.bench_env import code_commit  # noqa: E402
from benchmarks.bench_learner import MATMUL_OPS, build_learners  # noqa: E402
from tb3nav.modules.compiled import INDUCTOR_OPTIONS  # noqa: E402
from tb3nav.platform.config import register_configs  # noqa: E402

PIECES = ("model_loss", "actor_loss", "value_loss", "rest_of_loss", "zero_grad_and_backward", "optimizer_step",
          "rest_of_update")


class PieceClock:
    """Process CPU time of the pieces of :data:`PIECES`, from hooks on the learner's loss modules and optimiser."""

    def __init__(self, learner):
        self.totals, self._start, self._handles = defaultdict(float), {}, []
        for name in ("model_loss", "actor_loss", "value_loss"):
            self._time_forward(getattr(learner, name), name)
        self._time_forward(learner.loss, "loss")
        self._handles += [learner.optimizer.register_step_pre_hook(self._optimizer_starts),
                          learner.optimizer.register_step_post_hook(self._optimizer_ends)]

    def _time_forward(self, module: torch.nn.Module, name: str) -> None:
        def starts(*_):
            self._start[name] = time.process_time()

        def ends(*_):
            self.totals[name] += time.process_time() - self._start[name]
            self._start["loss_returned"] = time.process_time()

        self._handles += [module.register_forward_pre_hook(starts), module.register_forward_hook(ends)]

    def _optimizer_starts(self, *_):
        now = time.process_time()
        self.totals["zero_grad_and_backward"] += now - self._start["loss_returned"]
        self._start["optimizer"] = now

    def _optimizer_ends(self, *_):
        self.totals["optimizer_step"] += time.process_time() - self._start["optimizer"]

    def per_update(self, update_cpu_s: float, updates: int) -> dict[str, float]:
        t = {key: value / updates for key, value in self.totals.items()}
        parts = {"model_loss": t["model_loss"], "actor_loss": t["actor_loss"], "value_loss": t["value_loss"],
                 "rest_of_loss": t["loss"] - t["model_loss"] - t["actor_loss"] - t["value_loss"],
                 "zero_grad_and_backward": t["zero_grad_and_backward"], "optimizer_step": t["optimizer_step"]}
        parts["rest_of_update"] = update_cpu_s - sum(parts.values())
        return {key: round(parts[key], 5) for key in PIECES}

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()


def timed_pieces(learner, replay, updates: int) -> tuple[float, dict[str, float]]:
    """(process CPU s per update, :data:`PIECES` in CPU s per update) over ``updates`` fresh samples."""
    clock = PieceClock(learner)
    start = time.process_time()
    for _ in range(updates):
        learner.update(replay.sample())
    update_cpu_s = (time.process_time() - start) / updates
    clock.remove()
    return round(update_cpu_s, 5), clock.per_update(update_cpu_s, updates)


def top_ops(learner, replay, rows: int = 12) -> dict:
    """The ATen ops of one update by self CPU time, the matrix products' share and the number of ATen calls."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        learner.update(replay.sample())
    aten = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in aten)
    matmul = sum(e.self_cpu_time_total for e in aten if e.key in MATMUL_OPS)
    ranked = sorted(aten, key=lambda e: e.self_cpu_time_total, reverse=True)[:rows]
    return {"aten_self_cpu_s": round(total / 1e6, 4), "matmul_share": round(matmul / total, 3),
            "aten_calls": sum(e.count for e in aten),
            "top_ops": [{"op": e.key, "self_cpu_s": round(e.self_cpu_time_total / 1e6, 4), "calls": e.count}
                        for e in ranked]}


def compile_networks(learner) -> int:
    """Compile, in place, the module of every ``TensorDictModule`` in the learner's loss; the number compiled."""
    seen = set()
    for wrapper in learner.loss.modules():
        network = getattr(wrapper, "module", None) if isinstance(wrapper, TensorDictModule) else None
        if isinstance(network, torch.nn.Module) and id(network) not in seen:
            seen.add(id(network))
            network.compile(dynamic=False, options=INDUCTOR_OPTIONS)
    return len(seen)


def _scalar_metrics(metrics) -> dict[str, float]:
    return {key: float(value) for key, value in metrics.items()}


def compare_compiled(eager, compiled, replay, updates: int) -> dict:
    """Interleaved updates of an eager and a network-compiled copy with the same weights, on the same samples."""
    compiled.load_state_dict(eager.state_dict())  # the eager copy has learnt in the measurements before
    networks = compile_networks(compiled)
    sample, seed = replay.sample(), 12345
    torch.manual_seed(seed)
    eager_metrics = _scalar_metrics(eager.update(sample))
    torch.manual_seed(seed)
    start = time.perf_counter()
    compiled_metrics = _scalar_metrics(compiled.update(sample))
    compiled.update(replay.sample())
    compile_wall_s = time.perf_counter() - start
    diff = max(abs(compiled_metrics[k] - v) / max(abs(v), 1e-8) for k, v in eager_metrics.items())
    eager.update(replay.sample())
    cpu = {"eager": 0.0, "compiled": 0.0}
    for _ in range(updates):
        sample = replay.sample()
        for name, learner in (("eager", eager), ("compiled", compiled)):
            start = time.process_time()
            learner.update(sample)
            cpu[name] += time.process_time() - start
    return {"networks": networks, "updates": updates, "compile_wall_s": round(compile_wall_s, 1),
            "eager_cpu_s_per_update": round(cpu["eager"] / updates, 5),
            "compiled_cpu_s_per_update": round(cpu["compiled"] / updates, 5),
            "cpu_ratio": round(cpu["eager"] / cpu["compiled"], 3), "first_update_max_rel_diff": float(f"{diff:.3g}")}


def profile(algo: str, beams: int, *, threads: int, updates: int, preset: str | None, compiled: bool) -> dict:
    torch.set_num_threads(threads)
    cfg, learners, replay = build_learners(algo, beams, num_robots=8, preset=preset, copies=2 if compiled else 1)
    eager = learners[0]
    eager.update(replay.sample())  # warm-up
    update_cpu_s, pieces = timed_pieces(eager, replay, updates)
    record = {"algo": algo, "preset": preset, "beams": beams, "threads": torch.get_num_threads(),
              "batch_size": int(cfg.algo.batch_size), "seq_len": int(cfg.algo.seq_len), "updates": updates,
              "update_cpu_s": update_cpu_s, "pieces_cpu_s": pieces,
              "pieces_share": {k: round(v / update_cpu_s, 3) for k, v in pieces.items()}, **top_ops(eager, replay)}
    if compiled:
        record["compiled_networks"] = compare_compiled(eager, learners[1], replay, updates)
    record.update({"load_average_1min": round(os.getloadavg()[0], 2), "torch": torch.__version__,
                   "cpu_count": os.cpu_count(), "code_commit": code_commit(),
                   "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="dreamerv3_small", help="a DreamerV3 algo config: dreamerv3, dreamerv3_small")
    parser.add_argument("--beams", type=int, default=360)
    parser.add_argument("--threads", default="1,2", help="torch intra-op threads, one record each: N or N,M")
    parser.add_argument("--updates", type=int, default=4, help="timed updates per measurement")
    parser.add_argument("--preset", default=None, help="an algo preset, e.g. debug (smoke runs)")
    parser.add_argument("--compiled-networks", action="store_true", help="also time a copy with compiled networks")
    parser.add_argument("--out", default="results/profile_dreamer.json")
    args = parser.parse_args(argv)
    threads_list = [int(t) for t in args.threads.split(",") if t.strip().isdigit() and int(t) >= 1]
    problem = (f"--algo: {args.algo!r} is not a DreamerV3 config; allowed: dreamerv3, dreamerv3_small"
               if args.algo not in ("dreamerv3", "dreamerv3_small")
               else f"--updates: {args.updates}; allowed: an integer >= 1" if args.updates < 1
               else f"--threads: {args.threads!r}; allowed: integers >= 1, comma-separated"
               if len(threads_list) != len(args.threads.split(",")) else None)
    if problem:
        sys.stderr.write(f"error: {problem}\n")
        raise SystemExit(2)
    register_configs()
    records = []
    for threads in threads_list:
        records.append(profile(args.algo, args.beams, threads=threads, updates=args.updates, preset=args.preset,
                               compiled=args.compiled_networks))
        print(json.dumps(records[-1]), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {len(records)} records to {out}")


if __name__ == "__main__":
    main()
