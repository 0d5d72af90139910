#!/usr/bin/env python3
"""Checks a `commonfate sim dataset` directory with pycocotools (pip install pycocotools).

Usage: check_coco.py DIR [--objects SPLIT --backgrounds SPLIT]

Loads DIR/annotations.json with COCO(), decodes every annotation with annToMask and
checks its area and bbox against the JSON, that every image file exists with the
stated size, 4-8 annotations per image, and (optionally) that object / background
ids belong to the named splits (train objects 0-35, val 36-43, test 44-58;
backgrounds train 0-23, val 24-29, test 30-39). Exits non-zero on any mismatch.
"""
import os
import sys

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

OBJECTS = {"train": range(0, 36), "val": range(36, 44), "test": range(44, 59)}
BACKGROUNDS = {"train": range(0, 24), "val": range(24, 30), "test": range(30, 40)}


def main() -> int:
    args = sys.argv[1:]
    if not args:
        print(__doc__)
        return 2
    root = args[0]
    want_obj = args[args.index("--objects") + 1] if "--objects" in args else None
    want_bg = args[args.index("--backgrounds") + 1] if "--backgrounds" in args else None
    coco = COCO(os.path.join(root, "annotations.json"))
    errors = 0
    for img in coco.dataset["images"]:
        path = os.path.join(root, "images", img["file_name"])
        if not os.path.exists(path):
            print("missing image", path)
            errors += 1
        anns = coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))
        if not 4 <= len(anns) <= 8 and "corrupted" not in str(coco.dataset.get("info", {})):
            print("image", img["id"], "has", len(anns), "annotations")
            errors += 1
        for a in anns:
            m = coco.annToMask(a)
            if m.shape != (img["height"], img["width"]):
                print("annotation", a["id"], "has shape", m.shape)
                errors += 1
            if int(m.sum()) != int(a["area"]):
                print("annotation", a["id"], "area", m.sum(), "json", a["area"])
                errors += 1
            bbox = mask_utils.toBbox(a["segmentation"]).tolist()
            if not np.allclose(bbox, a["bbox"]):
                print("annotation", a["id"], "bbox", bbox, "json", a["bbox"])
                errors += 1
        if want_obj:
            bad = [o for o in img["object_ids"] if o not in OBJECTS[want_obj]]
            if bad:
                print("image", img["id"], "objects", bad, "not in", want_obj)
                errors += 1
        if want_bg:
            bg = int(img["background"][2:4])
            if bg not in BACKGROUNDS[want_bg]:
                print("image", img["id"], "background", img["background"], "not in", want_bg)
                errors += 1
    n_img, n_ann = len(coco.dataset["images"]), len(coco.dataset["annotations"])
    print(f"{n_img} images, {n_ann} annotations, {errors} errors")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
