#!/usr/bin/env python3
"""Reference timing of an exported model with onnxruntime, for comparison with tract.

Runs the same work the proposal engine runs per image: trunk.onnx at every scale of the
model's config.json, on the padded sizes the engine uses (image resized by s, padded by
window/2 on each side, rounded up to multiples of 16), plus one mask.onnx batch.

    pip install onnxruntime numpy
    python3 model/bench/ort_bench.py --model MODEL_DIR [--width 430 --height 350] [--threads 2]

Prints per-scale median milliseconds and the total, as JSON with --json.
"""

import argparse
import json
import math
import os
import statistics
import time

import numpy as np
import onnxruntime as ort


def padded_size(width, height, scale, window, stride=16):
    """Same arithmetic as prepare() in model/src/proposals.rs."""
    sw = max(1, round_half_away(width * scale))
    sh = max(1, round_half_away(height * scale))
    pad = window // 2
    pw = math.ceil((sw + 2 * pad) / stride) * stride
    ph = math.ceil((sh + 2 * pad) / stride) * stride
    return ph, pw


def round_half_away(x):
    # Rust's f64::round rounds half away from zero; Python's round() rounds half to even.
    return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))


def median_ms(fn, iters, warmup=2):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="model directory (config.json, trunk.onnx, mask.onnx)")
    ap.add_argument("--width", type=int, default=430)
    ap.add_argument("--height", type=int, default=350)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--mask-batch", type=int, default=32)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    with open(os.path.join(args.model, "config.json")) as f:
        cfg = json.load(f)
    window, scales = cfg["window"], cfg["scales"]
    c, k = cfg["feature_channels"], window // 16

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    trunk = ort.InferenceSession(os.path.join(args.model, "trunk.onnx"), so, providers=["CPUExecutionProvider"])
    mask = ort.InferenceSession(os.path.join(args.model, "mask.onnx"), so, providers=["CPUExecutionProvider"])

    rng = np.random.default_rng(0)
    per_scale = []
    for s in scales:
        h, w = padded_size(args.width, args.height, s, window)
        x = rng.random((1, 3, h, w), dtype=np.float32)
        ms = median_ms(lambda: trunk.run(None, {"image": x}), args.iters)
        per_scale.append({"scale": s, "height": h, "width": w, "ms": ms})
    feeds = {"window": rng.random((args.mask_batch, c, k, k), dtype=np.float32)}
    f = cfg.get("refine_channels", 0)
    if f > 0:
        # A refining mask head also takes the window's stride-4 features [N, F, M, M].
        m = cfg["mask_size"]
        feeds["fine"] = rng.random((args.mask_batch, f, m, m), dtype=np.float32)
    mask_ms = median_ms(lambda: mask.run(None, feeds), args.iters)
    total = sum(p["ms"] for p in per_scale)
    result = {
        "runtime": f"onnxruntime {ort.__version__}",
        "threads": args.threads,
        "image": [args.width, args.height],
        "trunk_ms": per_scale,
        "trunk_total_ms": total,
        "mask_batch": args.mask_batch,
        "mask_ms": mask_ms,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['runtime']}, {args.threads} threads, {args.width}x{args.height}")
        for p in per_scale:
            print(f"  scale {p['scale']:.3f}  {p['width']}x{p['height']}  {p['ms']:.2f} ms")
        print(f"  trunk total {total:.2f} ms;  mask head batch {args.mask_batch}: {mask_ms:.2f} ms")


if __name__ == "__main__":
    main()
