"""onnxruntime's inference latency on a StageACT ONNX file, alone or interleaved with tract's.

Both sides time the network alone (inputs already in model space), batch 1, after 5 warm-up runs,
with the same thread counts (onnxruntime: intra-op threads = N, inter-op 1, sequential execution).

    python policy/train/bench_onnxruntime.py policy/models/fixtures/stageact_tiny.onnx --runs 200 --threads 1,2

With `--tract BIN` it measures both engines in alternating rounds, so that the drift of a noisy
machine hits them alike: each round runs onnxruntime `--runs` times in this process and
`BIN model bench MODEL --runs N --threads T --infer-only --json` once (its inference median, the
network run back to back as here), the order swapping every round. It reports, per thread count,
the median over rounds of each side's per-round median and the median of the per-round ratios
tract / onnxruntime. Short rounds interleave best (the VM drifts within seconds): 40 × 50.

`--gap-ms G` idles G ms before every timed run on both sides (`model bench --gap-ms G`), as a
30 Hz control loop leaves the machine between inferences: caches and idle threads go cold, and
each engine pays for waking its pool.

    python policy/train/bench_onnxruntime.py policy/models/fixtures/stageact_tiny.onnx \\
        --tract target/release/stageact --rounds 40 --runs 50 --threads 1,2 [--gap-ms 30]

Prints JSON: {"model", "onnxruntime": version, "runs", "results": [{"threads", "median_ms",
"p99_ms", "min_ms"}]}; interleaved, each result also has "tract_median_ms", "ratio_median",
"ratios" and the per-round medians.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort


def percentile(sorted_ms: list[float], p: float) -> float:
    """Nearest rank, as `stageact model bench` computes it."""
    n = len(sorted_ms)
    return sorted_ms[min(max(math.ceil(p * n), 1), n) - 1]


def session(model: str, threads: int) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def time_ort(sess: ort.InferenceSession, feeds: dict, runs: int, gap_ms: float = 0.0) -> list[float]:
    times = []
    for _ in range(runs):
        if gap_ms:
            time.sleep(gap_ms / 1e3)
        t = time.perf_counter()
        sess.run(None, feeds)
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return times


def tract_median(binary: str, extra: list[str], model: str, runs: int, threads: int, gap_ms: float) -> float:
    args = [binary, "model", "bench", model, "--runs", str(runs), "--threads", str(threads), "--infer-only"]
    args += ["--gap-ms", str(gap_ms), "--json", *extra]
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(args)} exited with {done.returncode}: {done.stderr.strip()}")
    return json.loads(done.stdout)["results"][0]["infer_median_ms"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--runs", type=int, default=200, help="timed runs per engine (per round with --tract)")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--tract", metavar="BIN", help="the stageact binary: interleave its `model bench` with onnxruntime")
    parser.add_argument("--tract-arg", action="append", default=[], help="an extra argument for `model bench` (repeatable)")
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds with --tract")
    parser.add_argument("--gap-ms", type=float, default=0.0, help="idle before each timed run (both engines)")
    args = parser.parse_args()
    if args.runs < 1 or args.rounds < 1:
        sys.exit(f"--runs {args.runs} --rounds {args.rounds}: expected at least 1 each")
    if not 0 <= args.gap_ms <= 10_000:
        sys.exit(f"--gap-ms {args.gap_ms}: expected 0 to 10000")

    proto = onnx.load(args.model)
    rng = np.random.default_rng(0)
    feeds = {}
    for inp in proto.graph.input:
        shape = [d.dim_value for d in inp.type.tensor_type.shape.dim]
        feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)

    results = []
    for threads in [int(t) for t in args.threads.split(",")]:
        sess = session(args.model, threads)
        for _ in range(5):
            sess.run(None, feeds)
        if not args.tract:
            times = time_ort(sess, feeds, args.runs, args.gap_ms)
            results.append(
                {"threads": threads, "median_ms": percentile(times, 0.5), "p99_ms": percentile(times, 0.99), "min_ms": times[0]}
            )
            continue
        ort_rounds, tract_rounds, pooled = [], [], []
        for r in range(args.rounds):
            if r % 2:
                tract_rounds.append(tract_median(args.tract, args.tract_arg, args.model, args.runs, threads, args.gap_ms))
            times = time_ort(sess, feeds, args.runs, args.gap_ms)
            pooled += times
            ort_rounds.append(percentile(times, 0.5))
            if not r % 2:
                tract_rounds.append(tract_median(args.tract, args.tract_arg, args.model, args.runs, threads, args.gap_ms))
        ratios = sorted(t / o for t, o in zip(tract_rounds, ort_rounds))
        pooled.sort()
        results.append(
            {
                "threads": threads,
                "median_ms": statistics.median(ort_rounds),
                "p99_ms": percentile(pooled, 0.99),
                "min_ms": pooled[0],
                "tract_median_ms": statistics.median(tract_rounds),
                "ratio_median": statistics.median(ratios),
                "ratios": [round(x, 3) for x in ratios],
                "onnxruntime_round_medians_ms": [round(x, 3) for x in ort_rounds],
                "tract_round_medians_ms": [round(x, 3) for x in tract_rounds],
            }
        )
    doc = {"model": args.model, "onnxruntime": ort.__version__, "runs": args.runs, "gap_ms": args.gap_ms, "results": results}
    if args.tract:
        doc |= {"tract": " ".join([args.tract, *args.tract_arg]), "rounds": args.rounds}
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
