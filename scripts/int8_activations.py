#!/usr/bin/env python3
"""Full int8 XFeat (activations too) against f32, in tract and onnxruntime, in one run.

The shipped `xfeat_int8.onnx` quantises weights only (DequantizeLinear before each Conv), so
it computes in f32. This script builds the two full-int8 forms onnxruntime's static
quantiser writes (QDQ and QOperator/QLinearConv; every Conv, per-channel int8 weights, uint8
activations, MinMax calibration on training-scene renders), then times, alternating in one
run:
- onnxruntime, 1 intra-op thread, ORT_ENABLE_ALL, on each file (process CPU time per run);
- tract through the runtime (`kprl-models bench`, process CPU time per `extract()`);
and reports how far each file's outputs are from f32 in onnxruntime (global-descriptor
cosine, overlap of the 256 highest heatmap cells) on held-out renders.

    python3 scripts/int8_activations.py [--out DIR]

Needs the release binaries (`cargo build --release --locked --bins`), the generated
`models/generated/xfeat.onnx`, and `pip install onnx onnxruntime pillow`. Calibration views
come from the training scenes only (start and goal poses of `kprl-sim episodes --split
train`); no val or test scene is rendered.
"""
import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")
F32 = os.path.join(ROOT, "models", "generated", "xfeat.onnx")


def render_views(out_dir, episodes):
    import json

    eps_file = os.path.join(out_dir, "train_episodes.json")
    subprocess.run(
        [os.path.join(BIN, "kprl-sim"), "episodes", "--split", "train", "--count", str(episodes),
         "--out", eps_file],
        check=True, capture_output=True)
    paths = []
    for e in json.load(open(eps_file))["episodes"]:
        for k in ("start", "goal"):
            p = e[k]
            png = os.path.join(out_dir, f"{e['id']:03d}_{k}.png")
            subprocess.run(
                [os.path.join(BIN, "kprl-sim"), "render", "--scene", str(e["scene_seed"]),
                 "--pose", f"{p['x']},{p['y']},{math.degrees(p['yaw'])}", "--out", png,
                 "--width", "160", "--height", "120"],
                check=True, capture_output=True)
            paths.append(png)
    return paths


def gray(png):
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"), dtype=np.float32)
    # The extractor contract's input: BT.601 luma / 255, NCHW [1, 1, H, W].
    g = (0.299 * a[..., 0] + 0.587 * a[..., 1] + 0.114 * a[..., 2]) / 255.0
    return g[None, None].astype(np.float32)


def quantise(calib, out, fmt):
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{"image": x} for x in calib])

        def get_next(self):
            return next(self.it, None)

    quantize_static(F32, out, Reader(),
                    quant_format=QuantFormat.QDQ if fmt == "qdq" else QuantFormat.QOperator,
                    op_types_to_quantize=["Conv"], per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax)


def ort_session(path):
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads = 1
    o.inter_op_num_threads = 1
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])


def tract_cpu_ms(path, iters):
    o = subprocess.run([os.path.join(BIN, "kprl-models"), "bench", "--iters", str(iters), path],
                       check=True, capture_output=True, text=True)
    text = o.stdout + o.stderr
    cpu = re.search(r"process CPU time per extract\(\): ([0-9.]+) ms", text)
    med = re.search(r"median ([0-9.]+) ms", text)
    if not cpu or not med:
        sys.exit(f"kprl-models bench {path}: unexpected output:\n{text}")
    return float(cpu.group(1)), float(med.group(1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="keep the renders and int8 files here (default: a temp dir)")
    ap.add_argument("--episodes", type=int, default=48, help="training episodes rendered (2 views each)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timing rounds")
    a = ap.parse_args()
    for b in ("kprl-sim", "kprl-models"):
        if not os.path.exists(os.path.join(BIN, b)):
            sys.exit(f"{b} not built: run `cargo build --release --locked --bins` first")
    if not os.path.exists(F32):
        sys.exit(f"{F32} missing: `kprl-run --backend sim` (or `cargo test`) generates it")
    out = a.out or tempfile.mkdtemp(prefix="kprl-int8-")
    os.makedirs(out, exist_ok=True)
    views = [gray(p) for p in render_views(out, a.episodes)]
    calib, held = views[0::2], views[1::2]
    files = {"f32 (shipped xfeat.onnx)": F32}
    for fmt in ("qdq", "qoperator"):
        path = os.path.join(out, f"xfeat_{fmt}.onnx")
        quantise(calib, path, fmt)
        files[f"int8 activations, {fmt}"] = path
    sessions = {k: ort_session(p) for k, p in files.items()}
    ort_ms = {k: [] for k in files}
    tract_ms = {k: [] for k in files}
    for _ in range(a.rounds):
        for k, s in sessions.items():
            for _ in range(5):
                s.run(None, {"image": held[0]})
            # CPU time, as for tract: the other core's load does not count.
            t = time.process_time()
            for i in range(40):
                s.run(None, {"image": held[i % len(held)]})
            ort_ms[k].append((time.process_time() - t) / 40 * 1e3)
            tract_ms[k].append(tract_cpu_ms(files[k], 100)[0])
    ref = sessions["f32 (shipped xfeat.onnx)"]
    names = [o.name for o in ref.get_outputs()]
    base_ort = np.array(ort_ms["f32 (shipped xfeat.onnx)"])
    base_tract = np.array(tract_ms["f32 (shipped xfeat.onnx)"])
    print(f"{len(held)} held-out renders, {len(calib)} calibration renders; medians of {a.rounds} "
          "alternating rounds; ratios per round, then the median\n")
    print("| file | onnxruntime CPU ms | / f32 | tract CPU ms | / f32 | tract / onnxruntime | "
          "global cosine to f32 (median, min) | top-256 heatmap overlap (median) |")
    print("|---|---|---|---|---|---|---|---|")
    for k, s in sessions.items():
        cos, overlap = [], []
        for x in held:
            r = dict(zip(names, ref.run(None, {"image": x})))
            q = dict(zip(names, s.run(None, {"image": x})))
            g1, g2 = r["global"].ravel(), q["global"].ravel()
            cos.append(float(g1 @ g2 / (np.linalg.norm(g1) * np.linalg.norm(g2))))
            h1, h2 = r["heatmap"].ravel(), q["heatmap"].ravel()
            overlap.append(len(set(np.argsort(-h1)[:256]) & set(np.argsort(-h2)[:256])) / 256)
        o, t = np.array(ort_ms[k]), np.array(tract_ms[k])
        print(f"| {k} | {np.median(o):.3f} | {np.median(o / base_ort):.2f} | {np.median(t):.2f} | "
              f"{np.median(t / base_tract):.2f} | {np.median(t / o):.2f} | "
              f"{np.median(cos):.4f}, {min(cos):.4f} | {np.median(overlap):.3f} |")
    print(f"\nfiles: {out}")


if __name__ == "__main__":
    main()
