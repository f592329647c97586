#!/usr/bin/env python3
"""tract (ours, via kprl-bench) vs onnxruntime on the same ONNX files and the same inputs,
single thread, and the tract/onnxruntime ratio and each runtime's share of the FMA peak per
file, in one run.

    scripts/bench_vs_ort.py [FILE.onnx ...] [--iters 300] [--rounds 3] [--json OUT.json]

Default files: the generated XFeat extractor (f32, int8) and the shipped policy (f32, int8).
`kprl-bench onnx --write` dumps each file's fixed inputs and tract's outputs; this script feeds
the same inputs to onnxruntime (intra_op_num_threads=1, sequential) and prints the max abs
difference of the outputs next to the timings. The machine is shared and noisy, so the two
runtimes alternate in --rounds rounds; a file's ratio is the median of its per-round ratios of
medians, for wall time and for the thread's CPU time (a run longer than a scheduler slice is
often preempted on a loaded machine: wall time then counts the wait, CPU time does not).
onnxruntime: intra_op_num_threads=1, ORT_SEQUENTIAL, graph_optimization_level ORT_ENABLE_ALL.

Share of peak: the file's multiply-add FLOPs (2 x MACs of Conv, MatMul, Gemm and GRU, from
the ONNX graph with its static shapes; element-wise ops not counted; for an int8 file the
same MACs, so its share is f32-equivalent) over the runtime's median CPU time, over one
thread's f32 FMA peak measured in the same run (`kprl-bench peak`, best of 15, with the
widest FMA the CPU has: AVX-512F where present, else AVX2).
Needs: pip install -r scripts/requirements-ci.txt (and onnx); cargo build --release.
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper, shape_inference

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_FILES = [
    "models/generated/xfeat.onnx",
    "models/generated/xfeat_int8.onnx",
    "models/policy/keypointrl.onnx",
    "models/policy/keypointrl_int8.onnx",
]


def machine():
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = " ".join(open("/proc/loadavg").read().split()[:3]) if os.path.exists("/proc/loadavg") else ""
    return {"cpu": cpu, "cores": os.cpu_count(), "loadavg": load, "python": platform.python_version(),
            "onnxruntime": ort.__version__}


def model_flops(f):
    """2 x the multiply-accumulates of the file's Conv, MatMul, Gemm and GRU nodes."""
    m = shape_inference.infer_shapes(onnx.load(str(f)))
    shapes = {}
    for v in list(m.graph.input) + list(m.graph.value_info) + list(m.graph.output):
        dims = [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
        shapes[v.name] = dims
    for t in m.graph.initializer:
        shapes[t.name] = list(t.dims)
    def attr(n, name, default):
        for a in n.attribute:
            if a.name == name:
                return onnx.helper.get_attribute_value(a)
        return default
    macs = 0
    for n in m.graph.node:
        if n.op_type == "Conv":
            w, y = shapes.get(n.input[1]), shapes.get(n.output[0])
            if w is None or y is None or None in w or None in y:
                raise SystemExit(f"{f}: no static shape for Conv {n.name}")
            macs += int(np.prod(y)) * int(np.prod(w[1:]))
        elif n.op_type in ("MatMul", "Gemm"):
            a, y = shapes.get(n.input[0]), shapes.get(n.output[0])
            if a is None or y is None or None in a or None in y:
                raise SystemExit(f"{f}: no static shape for {n.op_type} {n.name}")
            k = a[0] if n.op_type == "Gemm" and attr(n, "transA", 0) else a[-1]
            macs += int(np.prod(y)) * k
        elif n.op_type == "GRU":
            x, w = shapes[n.input[0]], shapes[n.input[1]]
            hidden = w[1] // 3
            seq, batch, inp = x
            macs += seq * batch * 3 * hidden * (inp + hidden) * w[0]
    return 2 * macs


def fma_peak(bench):
    out = subprocess.run([str(bench), "peak", "--json"], check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["gflops"] * 1e9


def tract_time(bench, f, iters):
    out = subprocess.run([str(bench), "onnx", str(f), "--json", "--iters", str(iters)],
                         check=True, capture_output=True, text=True).stdout
    j = json.loads(out.strip().splitlines()[-1])
    return j["p50_ns"] / 1e6, j["cpu_p50_ns"] / 1e6


class OrtModel:
    def __init__(self, f, dump):
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(str(f), so, providers=["CPUExecutionProvider"])
        self.feeds = {}
        for i in self.sess.get_inputs():
            a = np.fromfile(dump / f"{i.name}.bin", dtype="<f4")
            self.feeds[i.name] = a.reshape(i.shape)
        self.names = [o.name for o in self.sess.get_outputs()]
        outs = self.sess.run(self.names, self.feeds)
        self.diff = {}
        for n, o in zip(self.names, outs):
            t = np.fromfile(dump / f"out_{n}.bin", dtype="<f4")
            self.diff[n] = float(np.max(np.abs(t - o.reshape(-1).astype(np.float32))))

    def time(self, iters, warmup=30):
        for _ in range(warmup):
            self.sess.run(self.names, self.feeds)
        t, c = [], []
        for _ in range(iters):
            c0 = time.thread_time_ns()
            a = time.perf_counter()
            self.sess.run(self.names, self.feeds)
            t.append(time.perf_counter() - a)
            c.append(time.thread_time_ns() - c0)
        return statistics.median(t) * 1e3, statistics.median(c) / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", default=DEFAULT_FILES)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bench", default=str(ROOT / "target/release/kprl-bench"))
    ap.add_argument("--json", help="also write the results to this file")
    a = ap.parse_args()
    bench = Path(a.bench)
    if not bench.exists():
        sys.exit(f"{bench}: not built; run cargo build --release --bin kprl-bench")
    files = [Path(f) if Path(f).is_absolute() else ROOT / f for f in a.files]
    m0 = machine()
    flops = {f: model_flops(f) for f in files}
    peak = fma_peak(bench)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([str(bench), "onnx", *map(str, files), "--write", str(tmp), "--iters", "1",
                        "--warmup", "0"], check=True, capture_output=True)
        models = {f: OrtModel(f, tmp / f.stem) for f in files}
        res = {f: {"tract": [], "ort": [], "tract_cpu": [], "ort_cpu": []} for f in files}
        for r in range(a.rounds):
            for f in files:
                w, c = tract_time(bench, f, a.iters)
                res[f]["tract"].append(w)
                res[f]["tract_cpu"].append(c)
                w, c = models[f].time(a.iters)
                res[f]["ort"].append(w)
                res[f]["ort_cpu"].append(c)
            print(f"round {r + 1}/{a.rounds} done", file=sys.stderr)
        peak = max(peak, fma_peak(bench))
    rows = []
    for f in files:
        t, o = res[f]["tract"], res[f]["ort"]
        tc, oc = res[f]["tract_cpu"], res[f]["ort_cpu"]
        ratio = statistics.median([x / y for x, y in zip(t, o)])
        ratio_cpu = statistics.median([x / y for x, y in zip(tc, oc)])
        rows.append({"file": str(f.relative_to(ROOT)) if f.is_relative_to(ROOT) else str(f),
                     "tract_ms": statistics.median(t), "ort_ms": statistics.median(o),
                     "ratio": ratio, "tract_cpu_ms": statistics.median(tc),
                     "ort_cpu_ms": statistics.median(oc), "ratio_cpu": ratio_cpu,
                     "tract_rounds_ms": t, "ort_rounds_ms": o,
                     "max_abs_diff": max(models[f].diff.values()),
                     "gflop": flops[f] / 1e9,
                     "tract_peak_share": flops[f] / (statistics.median(tc) * 1e-3) / peak,
                     "ort_peak_share": flops[f] / (statistics.median(oc) * 1e-3) / peak})
    m1 = machine()
    print(f"tract (kprl-bench) vs onnxruntime {ort.__version__}, 1 thread, median of {a.iters} runs x "
          f"{a.rounds} alternating rounds; {m0['cpu']}, {m0['cores']} cores, "
          f"load avg {m0['loadavg']} -> {m1['loadavg']}; f32 FMA peak {peak / 1e9:.1f} GFLOP/s "
          f"(kprl-bench peak)")
    print()
    print("| model | GFLOP | tract ms | ORT ms | tract/ORT | tract CPU ms | ORT CPU ms "
          "| tract/ORT (CPU) | tract % peak | ORT % peak | max abs diff |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['file']} | {r['gflop']:.4f} | {r['tract_ms']:.3f} | {r['ort_ms']:.3f} | "
              f"{r['ratio']:.2f} | {r['tract_cpu_ms']:.3f} | {r['ort_cpu_ms']:.3f} | "
              f"{r['ratio_cpu']:.2f} | {100 * r['tract_peak_share']:.0f} % | "
              f"{100 * r['ort_peak_share']:.0f} % | {r['max_abs_diff']:.1e} |")
    print()
    print("ms = median wall time per run; CPU = median CPU time of the running thread per run "
          "(excludes time spent preempted on a loaded machine); % peak = FLOP / CPU time / "
          "FMA peak.")
    if a.json:
        Path(a.json).write_text(json.dumps({"machine_before": m0, "machine_after": m1,
                                            "iters": a.iters, "rounds": a.rounds,
                                            "fma_peak_gflops": peak / 1e9, "rows": rows},
                                           indent=2) + "\n")


if __name__ == "__main__":
    main()
