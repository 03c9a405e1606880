"""Single-observation inference latency of deployed policies on one thread -> results/bench_policy.json.

    .venv/bin/python benchmarks/bench_policy.py                      # every configuration
    .venv/bin/python benchmarks/bench_policy.py --algos td3 --beams 10 --calls 200

For each algorithm (SAC, TD3, DDPG, DreamerV3's study preset, ``dreamerv3_small``) at 10 and 360 beams: the
deployable module (observation pipeline + evaluation policy, :mod:`tb3nav.platform.deploy`) in eager PyTorch, its
TorchScript file and its ONNX file through ONNX Runtime, each called once per control step with one robot's raw
inputs. Latency does not depend on the weights' values, so the networks are freshly built (the shapes are the
trained ones). Reports p50 and p99 in milliseconds over ``--calls`` calls after ``--warmup`` calls.

Goal (issue 20): p99 under 1 ms for the model-free policies and under 5 ms for DreamerV3's study preset, on one core
(the control step is 150 ms).
"""

from __future__ import annotations

import argparse
import json
import os
import platform as host
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "bench_policy.json"
ALGOS = ("sac", "td3", "ddpg", "dreamerv3", "dreamerv3_small")
GOALS_MS = {"sac": 1.0, "td3": 1.0, "ddpg": 1.0, "dreamerv3": 5.0}


def build(algo: str, beams: int):
    """The env stack and algorithm of ``algo`` at ``beams`` (one robot, tensor backend), as tb3nav-train builds
    them."""
    from hydra import compose, initialize_config_module

    from tb3nav.platform.config import register_configs
    from tb3nav.platform.loop import build_run

    register_configs()
    overrides = [f"algo={algo}", f"env.beams={beams}", "env.num_robots=1", "env.backend=tensor", "logger=files",
                 f"run_dir={tempfile.gettempdir()}/bench_policy_unused", "train.threads=1"]
    with initialize_config_module(config_module="tb3nav.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    return build_run(cfg)


def latency(fn, calls: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - start
    return {"p50_ms": float(np.percentile(times, 50) * 1e3), "p99_ms": float(np.percentile(times, 99) * 1e3),
            "mean_ms": float(times.mean() * 1e3), "calls": calls}


def measure(algo: str, beams: int, calls: int, warmup: int, workdir: Path) -> dict:
    from tb3nav.platform.deploy import deployable_policy
    from tb3nav.platform.exported import ExportedPolicy, export_files

    run = build(algo, beams)
    try:
        module = deployable_policy(run.env, run.algo.eval_policy)
    finally:
        run.env.close()
    stem = workdir / f"{algo}-{beams}"
    files = export_files(module, stem, ("onnx", "torchscript"), {
        "inputs": [{"name": n, "dtype": "bool" if n == "is_init" else "float32"} for n in module.input_names],
        "outputs": list(module.output_names), "recurrent": None})
    example = module.example_inputs(1)
    inputs = {name: value.numpy() for name, value in zip(module.input_names, example)}
    record = {"algo": algo, "beams": beams, "parameters": sum(p.numel() for p in module.parameters()),
              "onnx_bytes": files["onnx"].stat().st_size}
    with torch.no_grad():
        record["eager"] = latency(lambda: module(*example), calls, warmup)
    ts, ort = ExportedPolicy(files["torchscript"]), ExportedPolicy(files["onnx"])
    record["torchscript"] = latency(lambda: ts(**inputs), calls, warmup)
    record["onnxruntime"] = latency(lambda: ort(**inputs), calls, warmup)
    goal = GOALS_MS.get(algo)
    if goal is not None:
        record["goal_p99_ms"] = goal
        record["meets_goal"] = {kind: record[kind]["p99_ms"] < goal for kind in ("eager", "torchscript",
                                                                                   "onnxruntime")}
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument("--beams", nargs="+", type=int, default=[10, 360], choices=[10, 360])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--note", default="", help="e.g. 'measured under load from other processes'")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tb3nav.platform.provenance import code_state

    records = []
    with tempfile.TemporaryDirectory() as tmp:
        for algo in args.algos:
            for beams in args.beams:
                record = measure(algo, beams, args.calls, args.warmup, Path(tmp))
                records.append(record)
                print(json.dumps({k: record[k] for k in ("algo", "beams", "eager", "torchscript", "onnxruntime")}),
                      flush=True)
    import onnxruntime

    result = {
        "benchmark": "single-observation policy inference, one thread (torch.set_num_threads(1), ONNX Runtime "
                     "intra/inter-op threads 1), batch 1, raw inputs through the observation pipeline",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "code": code_state(ROOT),
        "note": args.note,
        "machine": {"platform": host.platform(), "processor": host.processor(), "cpus": os.cpu_count(),
                    "python": sys.version.split()[0], "torch": torch.__version__,
                    "onnxruntime": onnxruntime.__version__},
        "records": records,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
