#!/usr/bin/env python3
"""Scores `commonfate eval --predictions` output with pycocotools, to check that the AP
`commonfate eval` prints is pycocotools' AP.

    pip install pycocotools
    commonfate eval --model M --coco DIR [--limit N] --predictions pred.json
    python3 model/bench/coco_ap.py --coco DIR --predictions pred.json [--limit N]

Uses the same images as `eval --limit N` (the first N by id), class-agnostic, segm,
IoU thresholds 0.3 and 0.5, all areas, at most 100 detections per image.
"""

import argparse
import contextlib
import io
import json
import os

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--coco", required=True, help="COCO directory (annotations.json)")
    ap.add_argument("--predictions", required=True, help="COCO results JSON from `eval --predictions`")
    ap.add_argument("--limit", type=int, default=None, help="first N images by id, as `eval --limit`")
    args = ap.parse_args()

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(os.path.join(args.coco, "annotations.json"))
    img_ids = sorted(gt.getImgIds())
    if args.limit is not None:
        img_ids = img_ids[: args.limit]
    with open(args.predictions) as f:
        dets = json.load(f)
    dets = [d for d in dets if d["image_id"] in set(img_ids)]
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(dets) if dets else COCO()
        ev = COCOeval(gt, dt, "segm")
        ev.params.imgIds = img_ids
        ev.params.iouThrs = np.array([0.3, 0.5])
        ev.params.areaRng = [ev.params.areaRng[0]]
        ev.params.areaRngLbl = ["all"]
        ev.params.maxDets = [100]
        ev.params.useCats = 0
        ev.evaluate()
        ev.accumulate()
    p = ev.eval["precision"]  # [T, R, K, A, M]
    out = {}
    for t, thr in enumerate([0.3, 0.5]):
        v = p[t, :, 0, 0, 0]
        out[f"ap{int(thr * 100)}"] = float(np.mean(v[v > -1])) if (v > -1).any() else -1.0
    out["images"] = len(img_ids)
    out["detections"] = len(dets)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
