"""Per-trial cost of acqlib's vision stages (first_frame + segment_food) against a straightforward transcription of the
reference's image steps (full-image Telea inpaints, 10-attempt k-means on every pixel, full-image morphology).

    python benchmarks/bench_vision.py [RAW_DIR] [--trials N] [--repeat R]

Without RAW_DIR a synthetic dataset (pipeline.synth, seed 0) is written to a temporary directory. Each trial's
tables come through the real reader and ingest stage; the timed part is first_frame.run + segment_food.run on one
trial (image decoding and the surface PNG encoding included: the artifacts carry images encoded). The image steps
alone (plate, plane, surface, food ellipses on decoded arrays) are timed too. Prints per-trial CPU and wall times,
their ratios and the largest food-origin difference between the two paths (each item against its nearest).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import raw  # noqa: E402
from stages import first_frame, ingest, segment_food  # noqa: E402
from stages.common import vision  # noqa: E402


def ingest_trials(raw_dir, n):
    out = []
    for source in raw.discover(raw_dir):
        t = ingest.run(raw.read(source), dict(ingest.STAGE["params"]))
        if "images" in t:
            out.append(t)
        if len(out) >= n:
            break
    return out


def image_steps(rgb, depth, food, fast):
    """The image work alone (no PNG decoding/encoding, no tables): plate, plane, surface, food ellipses."""
    p = vision.VISION_DEFAULTS
    plate = vision.find_plate(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), p)
    plane = vision.fit_table_plane(depth, plate, p, fast)
    vision.surface_depth(depth, plane, p)
    k = p["food_k_hard"] if any(h in food for h in p["hard_foods"]) else p["food_k"]
    return vision.food_ellipses(rgb, k, p, fast)


def cpu_ms(f, repeat):
    best = np.inf
    for _ in range(repeat):
        c0 = time.process_time()
        f()
        best = min(best, time.process_time() - c0)
    return 1e3 * best


def run_trial(t, image_path):
    items = first_frame.run(t, {"image_path": image_path})["food_items"]
    return segment_food.run({**t, "food_items": items, "segments": pd.DataFrame(), "smoothed_poses": pd.DataFrame()},
                            {})["food_frames"]


def timed(t, image_path, repeat):
    """(best wall s, best CPU s, food frames). CPU time is the figure to trust on a shared machine (one OpenCV
    thread, so it is not inflated by thread sums); wall time is shown too."""
    wall, cpu, ff = [], [], None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        ff = run_trial(t, image_path)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu), ff


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw_dir", nargs="?")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3, help="fast-path repeats (the minimum is kept)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # both paths single-threaded: CPU time then measures the work, not the thread count
    with tempfile.TemporaryDirectory() as tmp:
        raw_dir = args.raw_dir
        if raw_dir is None:
            from pipeline.synth import synthesize
            raw_dir = Path(tmp) / "raw"
            synthesize(raw_dir, size="default", seed=0)
        trials = ingest_trials(raw_dir, args.trials)
    rows = []
    for t in trials:
        tid = t["trials"]["trial_id"].iloc[0]
        fast_w, fast_c, fast = timed(t, "fast", args.repeat)
        ref_w, ref_c, ref = timed(t, "reference", 1)
        d = np.nan
        if len(fast) and len(ref):  # each fast item against its nearest reference item
            a, b = fast[["x", "y", "z"]].to_numpy(), ref[["x", "y", "z"]].to_numpy()
            d = float(np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1).max())
        im = t["images"]
        rgb = vision.decode_png(im.loc[im["kind"] == "rgb", "encoded"].iloc[0], cv2.IMREAD_COLOR)
        depth = vision.decode_png(im.loc[im["kind"] == "depth", "encoded"].iloc[0], cv2.IMREAD_ANYDEPTH)
        food = str(t["trials"]["food_raw"].iloc[0])
        img_fast = cpu_ms(lambda: image_steps(rgb, depth, food, True), args.repeat)
        img_ref = cpu_ms(lambda: image_steps(rgb, depth, food, False), 1)
        rows.append({"trial_id": tid, "img_fast_ms": img_fast, "img_ref_ms": img_ref,
                     "fast_cpu_ms": 1e3 * fast_c, "ref_cpu_ms": 1e3 * ref_c,
                     "fast_wall_ms": 1e3 * fast_w, "ref_wall_ms": 1e3 * ref_w, "cpu_ratio": ref_c / fast_c,
                     "items": f"{len(fast)}/{len(ref)}", "max_origin_diff_mm": 1e3 * d})
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 160, "display.float_format", "{:.1f}".format):
        print(df.to_string(index=False))
    if len(df):
        print(f"\nper trial (CPU): fast {df.fast_cpu_ms.mean():.1f} ms, reference transcription "
              f"{df.ref_cpu_ms.mean():.0f} ms, ratio {df.ref_cpu_ms.sum() / df.fast_cpu_ms.sum():.1f}x "
              f"(wall {df.ref_wall_ms.sum() / df.fast_wall_ms.sum():.1f}x); image steps alone: fast "
              f"{df.img_fast_ms.mean():.1f} ms vs {df.img_ref_ms.mean():.0f} ms, "
              f"{df.img_ref_ms.sum() / df.img_fast_ms.sum():.1f}x; largest origin difference "
              f"{np.nanmax(df.max_origin_diff_mm):.2f} mm; item counts equal in "
              f"{sum(a == b for a, b in (s.split('/') for s in df['items']))}/{len(df)} trials")
    return df


if __name__ == "__main__":
    main()
