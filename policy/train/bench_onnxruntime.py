"""onnxruntime's inference latency on a StageACT ONNX file, to compare with `stageact model bench`.

Both sides time the network alone (inputs already in model space), batch 1, after 5 warm-up runs,
with the same thread counts (onnxruntime: intra-op threads = N, inter-op 1, sequential execution).

    python policy/train/bench_onnxruntime.py policy/models/stageact_tiny.onnx --runs 200 --threads 1,2

Prints JSON: {"model": ..., "onnxruntime": version, "results": [{"threads", "median_ms", "p99_ms", "min_ms"}]}.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import onnx
import onnxruntime as ort


def percentile(sorted_ms: list[float], p: float) -> float:
    """Nearest rank, as `stageact model bench` computes it."""
    n = len(sorted_ms)
    return sorted_ms[min(max(math.ceil(p * n), 1), n) - 1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--threads", default="1,2")
    args = parser.parse_args()

    proto = onnx.load(args.model)
    rng = np.random.default_rng(0)
    feeds = {}
    for inp in proto.graph.input:
        shape = [d.dim_value for d in inp.type.tensor_type.shape.dim]
        feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)

    results = []
    for threads in [int(t) for t in args.threads.split(",")]:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
        for _ in range(5):
            sess.run(None, feeds)
        times = []
        for _ in range(args.runs):
            t = time.perf_counter()
            sess.run(None, feeds)
            times.append((time.perf_counter() - t) * 1e3)
        times.sort()
        results.append(
            {"threads": threads, "median_ms": percentile(times, 0.5), "p99_ms": percentile(times, 0.99), "min_ms": times[0]}
        )
    print(json.dumps({"model": args.model, "onnxruntime": ort.__version__, "runs": args.runs, "results": results}, indent=2))


if __name__ == "__main__":
    main()
