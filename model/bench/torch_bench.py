#!/usr/bin/env python3
"""The commonfate network in PyTorch, for timing training steps side by side.

Builds the network a commonfate `config.json` describes (the same layers, shapes and
parameter count as model/src/net.rs), then times training steps the way
`commonfate bench train` does: --warmup untimed steps, then the mean of --steps steps, each a
forward pass, binary cross-entropy, backward pass and an AdamW update (lr 1e-3, weight decay
5e-4) on one batch of crops. A score step trains the window score logit, a mask step the
window's M×M mask logits (with the stride-4 refinement when the config has it).

Prints one JSON object on stdout: parameters, threads, torch version and the mean seconds of
each step kind per variant. Usually run by `commonfate bench train --reference torch`; it
runs alone too:

    python3 model/bench/torch_bench.py --config model-dir/config.json --steps 30

Needs `pip install torch`.
"""

import argparse
import json
import sys
import time

try:
    import torch
    from torch import nn
    import torch.nn.functional as F
except ImportError:  # pragma: no cover - reported to the caller
    print(json.dumps({"error": "PyTorch is not installed (pip install torch)"}))
    sys.exit(3)


class ConvBn(nn.Module):
    def __init__(self, cin, cout, kernel, stride):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return self.bn(self.conv(x))


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = ConvBn(cin, cout, 3, stride)
        self.conv2 = ConvBn(cout, cout, 3, 1)
        self.down = ConvBn(cin, cout, 1, stride) if (cin != cout or stride != 1) else None

    def forward(self, x):
        shortcut = self.down(x) if self.down is not None else x
        y = F.relu(self.conv1(x))
        return F.relu(self.conv2(y) + shortcut)


def fine_tap(cfg):
    """(n, channels): the activation after the stem and the first n blocks at stride 4."""
    stride = cfg["stem_stride"] * (2 if cfg["stem_pool"] else 1)
    tap = (0, cfg["stem_channels"]) if stride == 4 else None
    n = 0
    for stage in cfg["stages"]:
        for b in range(stage["blocks"]):
            if b == 0:
                stride *= stage["stride"]
            n += 1
            if stride == 4:
                tap = (n, stage["channels"])
    return tap


class Net(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.stem = ConvBn(3, cfg["stem_channels"], cfg["stem_kernel"], cfg["stem_stride"])
        self.pool = nn.MaxPool2d(3, 2, 1) if cfg["stem_pool"] else None
        blocks, cin = [], cfg["stem_channels"]
        for stage in cfg["stages"]:
            for b in range(stage["blocks"]):
                blocks.append(BasicBlock(cin, stage["channels"], stage["stride"] if b == 0 else 1))
                cin = stage["channels"]
        self.blocks = nn.ModuleList(blocks)
        c = cfg["feature_channels"]
        self.reduce = nn.Conv2d(cin, c, 1)
        self.k = cfg["window"] // cfg["stride"]
        score, prev = [], c
        for i, h in enumerate(cfg["score_hidden"]):
            score.append(nn.Conv2d(prev, h, self.k if i == 0 else 1))
            prev = h
        score.append(nn.Conv2d(prev, 1, 1))
        self.score = nn.ModuleList(score)
        m = cfg["mask_size"]
        self.mask_fc1 = nn.Linear(c * self.k * self.k, cfg["mask_hidden"])
        self.mask_fc2 = nn.Linear(cfg["mask_hidden"], m * m)
        self.tap = None
        self.fine = self.refine1 = self.refine2 = None
        f = cfg.get("refine_channels", 0)
        if f > 0:
            self.tap, tap_channels = fine_tap(cfg)
            r = cfg["refine_hidden"]
            self.fine = nn.Conv2d(tap_channels, f, 1)
            self.refine1 = nn.Conv2d(1 + f, r, 3, padding=1)
            self.refine2 = nn.Conv2d(r, 1, 3, padding=1)
        self.register_buffer("mean", torch.tensor(cfg["mean"]).reshape(1, 3, 1, 1))
        self.register_buffer("inv_std", 1.0 / torch.tensor(cfg["std"]).reshape(1, 3, 1, 1))

    def trunk(self, x, want_fine):
        tap = self.tap if want_fine else None
        x = F.relu(self.stem((x - self.mean) * self.inv_std))
        if self.pool is not None:
            x = self.pool(x)
        fine = F.relu(self.fine(x)) if tap == 0 else None
        for i, block in enumerate(self.blocks):
            x = block(x)
            if tap == i + 1:
                fine = F.relu(self.fine(x))
        return F.relu(self.reduce(x)), fine

    def window(self, crops, want_fine):
        ctx, k = self.cfg["context"], self.k
        f, fine = self.trunk(crops, want_fine)
        if fine is not None:
            fine = fine[:, :, 4 * ctx : 4 * (ctx + k), 4 * ctx : 4 * (ctx + k)]
        return f[:, :, ctx : ctx + k, ctx : ctx + k], fine

    def window_score(self, crops):
        x, _ = self.window(crops, False)
        for i, conv in enumerate(self.score):
            x = conv(x)
            if i < len(self.score) - 1:
                x = F.relu(x)
        return x.reshape(-1)

    def window_mask(self, crops):
        window, fine = self.window(crops, True)
        n, m = window.shape[0], self.cfg["mask_size"]
        coarse = self.mask_fc2(self.mask_fc1(window.reshape(n, -1))).reshape(n, 1, m, m)
        if self.refine1 is not None:
            h = F.relu(self.refine1(torch.cat([coarse, fine], 1)))
            coarse = coarse + self.refine2(h)
        return coarse.reshape(n, m * m)


def crop_side(cfg):
    return cfg["window"] + 2 * cfg["context"] * cfg["stride"]


def time_steps(step, batches, steps, warmup):
    """`warmup` untimed steps, then the mean seconds of `steps` steps."""
    for i in range(warmup):
        step(*batches[i % len(batches)])
    start = time.perf_counter()
    for i in range(steps):
        step(*batches[i % len(batches)])
    return (time.perf_counter() - start) / steps


def bench(cfg, batch, steps, warmup, channels_last, compiled, seed):
    torch.manual_seed(seed)
    net = Net(cfg)
    memory = torch.channels_last if channels_last else torch.contiguous_format
    net = net.to(memory_format=memory).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=5e-4)
    s, m2 = crop_side(cfg), cfg["mask_size"] ** 2
    score_fn, mask_fn = net.window_score, net.window_mask
    if compiled:
        score_fn, mask_fn = torch.compile(score_fn), torch.compile(mask_fn)

    def score_step(x, y):
        opt.zero_grad(set_to_none=True)
        loss = F.binary_cross_entropy_with_logits(score_fn(x), y)
        loss.backward()
        opt.step()

    def mask_step(x, y):
        opt.zero_grad(set_to_none=True)
        loss = F.binary_cross_entropy_with_logits(mask_fn(x), y)
        loss.backward()
        opt.step()

    def crops():
        return torch.rand(batch, 3, s, s).contiguous(memory_format=memory)

    score_batches = [(crops(), (torch.rand(batch) < 0.5).float()) for _ in range(2)]
    mask_batches = [(crops(), (torch.rand(batch, m2) < 0.3).float()) for _ in range(2)]
    return {
        "score_s": time_steps(score_step, score_batches, steps, warmup),
        "mask_s": time_steps(mask_step, mask_batches, steps, warmup),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="a commonfate config.json")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per kind")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps before each timing")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--variants",
        default="eager",
        help="comma-separated: eager, channels_last, compile (channels_last + torch.compile)",
    )
    args = ap.parse_args()
    with open(args.config) as f:
        cfg = json.load(f)
    torch.set_num_threads(args.threads)
    out = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "batch": args.batch,
        "steps": args.steps,
        "crop": crop_side(cfg),
        "parameters": sum(p.numel() for p in Net(cfg).parameters() if p.requires_grad),
        "variants": {},
    }
    for variant in [v.strip() for v in args.variants.split(",") if v.strip()]:
        if variant not in ("eager", "channels_last", "compile"):
            ap.error(f"unknown variant {variant!r} (eager, channels_last, compile)")
        out["variants"][variant] = bench(
            cfg,
            args.batch,
            args.steps,
            args.warmup,
            channels_last=variant != "eager",
            compiled=variant == "compile",
            seed=args.seed,
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
