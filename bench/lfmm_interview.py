"""How near the truth a model's inter-view correspondence A is (docs/pipeline.md, "The inter-view correspondence").

    python bench/lfmm_interview.py --model DIR --data DIR [--pairs r2c3:r2c4,r2c3:r3c3,...]

For each neighbouring pair (k, l) of views and every subject of the model (sim captures with ground truth): the
average's pixel x of view k is prototype i's x + S_i^k(x) (the model's shapes), whose surface point the sim's depth
and cameras carry to view l; the mean over the prototypes of that motion is what A(k -> l)(x) should be (the
average is the mean shape). Prints, per pair, the median |A - that mean| inside the average's silhouette where every
prototype's point is seen in l, its median vector (the bias), and how far the prototypes' own motions spread about
their mean (the person-specific disparity, for scale). Pixels of the model's working size.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

DEFAULT_PAIRS = "r2c3:r2c4,r2c3:r3c3,r2c3:r3c4,r0c0:r0c1,r5c7:r4c6"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--pairs", default=DEFAULT_PAIRS)
    args = parser.parse_args()

    from capture.store import CaptureStore
    from pipeline.evaluate import true_correspondence
    from pipeline.grid_shapes import NEIGHBOURS
    from pipeline.model import LightFieldModel
    from pipeline.model_store import latest_captures
    from pipeline.warp import pixel_grid2

    model = LightFieldModel(args.model)
    store = CaptureStore(args.data)
    try:
        captures = latest_captures(store, model.subjects)
    finally:
        store.close()
    h, w = model.average_mask.shape[1:]
    grid = pixel_grid2(h, w)
    index = {v: i for i, v in enumerate(model.views)}
    report = {"model": str(args.model), "interview": model.info.get("interview", "average"), "pairs": {}}
    for pair in args.pairs.split(","):
        source, target = pair.split(":")
        k = index[source]
        step = (
            int(target[1:].split("c")[0]) - int(source[1:].split("c")[0]),
            int(target.split("c")[1]) - int(source.split("c")[1]),
        )
        a = np.asarray(model.interview[k, NEIGHBOURS.index(step)])
        motions = []
        for i, capture in enumerate(captures):
            points = grid + np.asarray(model.shapes[k, i], np.float32)
            forward, seen = true_correspondence(capture, source, target)
            big_h, big_w = seen.shape
            sx, sy = big_w / w, big_h / h  # pixel centres: x_big = (x + 0.5) * s - 0.5
            big = np.stack([(points[..., 0] + 0.5) * sx - 0.5, (points[..., 1] + 0.5) * sy - 0.5], -1)
            there = cv2.remap(forward, big.astype(np.float32), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            ok = cv2.remap(seen.astype(np.float32), big.astype(np.float32), None, cv2.INTER_NEAREST) > 0.5
            small = np.stack([(there[..., 0] + 0.5) / sx - 0.5, (there[..., 1] + 0.5) / sy - 0.5], -1)
            motions.append(np.where(ok[..., None], small - points, np.nan))
        stacked = np.stack(motions)
        valid = ~np.isnan(stacked[..., 0]).any(axis=0) & np.asarray(model.average_mask[k])
        mean = stacked.mean(axis=0)
        error = a[valid] - mean[valid]
        spread = np.linalg.norm(stacked[:, valid] - mean[valid][None], axis=-1)
        report["pairs"][pair] = {
            "pixels": int(valid.sum()),
            "a_error_median_px": round(float(np.median(np.linalg.norm(error, axis=-1))), 3),
            "a_bias_px": [round(float(v), 3) for v in np.median(error, axis=0)],
            "prototypes_spread_median_px": round(float(np.median(spread)), 3),
        }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
