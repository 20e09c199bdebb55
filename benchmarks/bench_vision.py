"""Per-trial cost of the first_frame stage, before and after a change, in one run; and acqlib's colour pipeline against a
straightforward transcription of the reference's image steps (full-image Telea inpaints, 10-attempt k-means on every
pixel, full-image morphology).

    python benchmarks/bench_vision.py [--raw NAME=DIR ...] [--baseline-repo DIR] [--trials N] [--repeat R]
                                      [--transcription]

Datasets: without --raw, the first N trials of the synthetic default set in both scenes ("clean" and "realistic",
seed 0) are written to a temporary directory. Each trial's tables come through the real reader and ingest stage.

Timed, per trial (CPU time of the best of R calls: the figure to trust on a shared machine; one OpenCV thread), for
each dataset:
  - after:          this checkout's first_frame.run with its defaults (robust segmentation, RANSAC plane);
  - after colour:   the same with segmentation=colour, plane=lsq (the released script's rules, fast path);
  - before:         with --baseline-repo, that checkout's first_frame.run with its own defaults (e.g. a worktree of the
                    commit before the change), loaded in this process under its own module objects.
Image decoding and the surface PNG encoding are included (the artifacts carry images encoded).
--transcription also times segmentation=colour against image_path=reference and prints their food-origin agreement.

    python benchmarks/bench_vision.py --accuracy RAW_DIR [--set PARAM=VALUE ...]

instead measures first_frame against a synthetic ground truth (RAW_DIR/ground_truth/foods.csv; e.g. the paper-size
realistic set: `acqlib synth DIR --size paper`): per trial ingest -> first_frame -> smooth -> segment_time ->
segment_food, then every truth piece matched to its nearest food frame: pieces found (one frame each, nothing else
reported), origin error, yaw error (mod pi), and whether the target at contact is the truth's target.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.common import raw  # noqa: E402
from stages import first_frame, ingest, segment_food  # noqa: E402


def call(module, tables, params=None):
    """A stage of this checkout called as the runner calls it (defaults and shared values under params)."""
    from pipeline import invoke
    from pipeline.stage import Stage
    return invoke.call(Stage.from_module(module.__name__), tables, params)


def call_params(module, params):
    if module is first_frame:
        from pipeline.stage import Stage
        return Stage.from_module(module.__name__).full_params(params)
    return params


def ingest_trials(raw_dir, n):
    out = []
    for source in raw.discover(raw_dir):
        t = call(ingest, raw.read(source), None)
        if "images" in t:
            out.append(t)
        if len(out) >= n:
            break
    return out


def load_baseline(repo: Path):
    """The first_frame module of another checkout, imported with its own `stages` package, then this checkout's
    modules put back (the baseline module keeps references to its own helpers)."""
    mine = {k: sys.modules.pop(k) for k in list(sys.modules) if k == "stages" or k.startswith("stages.")}
    sys.path.insert(0, str(repo))
    try:
        mod = importlib.import_module("stages.first_frame")
    finally:
        sys.path.remove(str(repo))
        for k in [k for k in sys.modules if k == "stages" or k.startswith("stages.")]:
            del sys.modules[k]
        sys.modules.update(mine)
    if Path(mod.__file__).resolve().is_relative_to(Path(__file__).resolve().parents[1]):
        raise SystemExit(f"--baseline-repo {repo}: imported this checkout's first_frame, not the baseline's")
    return mod


def cpu_best(f, repeat):
    best_c, best_w, out = np.inf, np.inf, None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        out = f()
        best_c, best_w = min(best_c, time.process_time() - c0), min(best_w, time.perf_counter() - w0)
    return 1e3 * best_c, 1e3 * best_w, out


def frames_of(t, items):
    return call(segment_food, {**t, "food_items": items, "segments": pd.DataFrame(), "smoothed_poses": pd.DataFrame()},
                            {})["food_frames"]


def accuracy(raw_dir: Path, params: dict) -> pd.DataFrame:
    from stages import segment_time, smooth
    truth = pd.read_csv(Path(raw_dir) / "ground_truth" / "foods.csv")
    rows = []
    for source in raw.discover(raw_dir):
        t = call(ingest, raw.read(source), None)
        if not len(t.get("trials", [])):
            continue
        tid = t["trials"]["trial_id"].iloc[0]
        a = call(first_frame, t, params)
        t["surfaces"] = a["surfaces"]
        t["smoothed_poses"] = call(smooth, t, None)["smoothed_poses"]
        t["segments"] = call(segment_time, t, None)["segments"]
        ff = call(segment_food, {"static_transforms": t["static_transforms"], "food_items": a["food_items"],
                               "segments": t["segments"], "smoothed_poses": t["smoothed_poses"]}, {})["food_frames"]
        want = truth[truth.trial_id == tid]
        row = {"trial_id": tid, "pieces": len(want), "found": len(ff)}
        if len(ff) and len(want):
            d = np.linalg.norm(want[["x", "y", "z"]].to_numpy()[:, None] - ff[["x", "y", "z"]].to_numpy()[None], axis=2)
            j = d.argmin(1)
            dy = (want["yaw"].to_numpy() - ff["rz"].to_numpy()[j]) % np.pi
            tgt = want["is_target"].to_numpy()
            row.update(one_each=len(set(j)) == len(want), max_origin_mm=1e3 * d.min(1).max(),
                       max_yaw_deg=float(np.degrees(np.minimum(dy, np.pi - dy)).max()),
                       target_ok=bool(ff["is_target"].to_numpy()[j][tgt].any()) and d.min(1)[tgt].max() < 0.005)
        rows.append(row)
    df = pd.DataFrame(rows)
    n = len(df)
    every = (df.found == df.pieces) & df.get("one_each", False)
    print(f"{n} trials: every piece found, nothing else: {int(every.sum())}; all origins within 5 mm: "
          f"{int((df.max_origin_mm < 5).sum())} (median of the per-trial max {df.max_origin_mm.median():.2f} mm); "
          f"all yaws within 5 deg: {int((df.max_yaw_deg < 5).sum())} (largest {df.max_yaw_deg.max():.1f} deg); "
          f"target right at contact: {int(df.target_ok.sum())} ({100 * df.target_ok.mean():.1f}%)")
    bad = df[~every | (df.max_origin_mm >= 5) | (df.max_yaw_deg >= 5) | ~df.target_ok.astype(bool)]
    if len(bad):
        with pd.option_context("display.width", 160, "display.float_format", "{:.2f}".format):
            print(bad.to_string(index=False))
    return df


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--accuracy", type=Path, metavar="RAW_DIR", help="measure against RAW_DIR's ground truth")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="PARAM=VALUE",
                    help="first_frame parameter for --accuracy (a JSON value, e.g. valley_depth=12)")
    ap.add_argument("--raw", action="append", default=[], metavar="NAME=DIR", help="a dataset to time on")
    ap.add_argument("--baseline-repo", type=Path, help="checkout whose first_frame is 'before'")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3, help="repeats per trial (the minimum is kept)")
    ap.add_argument("--transcription", action="store_true", help="also time the slow reference transcription")
    args = ap.parse_args(argv)
    if args.accuracy:
        import json
        return accuracy(args.accuracy, {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.sets)})
    cv2.setNumThreads(1)  # single-threaded: CPU time then measures the work, not the thread count
    variants = {"after": (first_frame, {}), "after colour": (first_frame, {"segmentation": "colour", "plane": "lsq"})}
    if args.baseline_repo:
        variants = {"before": (load_baseline(args.baseline_repo), {}), **variants}
    with tempfile.TemporaryDirectory() as tmp:
        sets = dict(kv.split("=", 1) for kv in args.raw)
        if not sets:
            from stages.common.synth import synthesize
            for scene in ("clean", "realistic"):
                sets[scene] = Path(tmp) / scene
                synthesize(sets[scene], size="default", seed=0, scene=scene, limit=args.trials)
        data = {name: ingest_trials(d, args.trials) for name, d in sets.items()}
    rows = []
    for name, trials in data.items():
        for t in trials:
            tid = t["trials"]["trial_id"].iloc[0]
            row = {"dataset": name, "trial_id": tid}
            for v, (mod, params) in variants.items():
                # this checkout's stage gets its full parameters, as from the runner; a baseline merges its own
                full = call_params(mod, params)
                c, w, out = cpu_best(lambda: mod.run(t, full), args.repeat)
                row[f"{v} cpu ms"], row[f"{v} wall ms"] = c, w
                row[f"{v} items"] = len(out["food_items"])
            if args.transcription:
                colour = {"segmentation": "colour", "plane": "lsq"}
                fast = frames_of(t, call(first_frame, t, colour)["food_items"])
                c, _, ref_items = cpu_best(lambda: call(first_frame, t, {"image_path": "reference"}), 1)
                ref = frames_of(t, ref_items["food_items"])
                row["transcription cpu ms"] = c
                if len(fast) and len(ref):
                    a, b = fast[["x", "y", "z"]].to_numpy(), ref[["x", "y", "z"]].to_numpy()
                    row["colour vs transcription mm"] = 1e3 * float(np.linalg.norm(a[:, None] - b[None], axis=2)
                                                                    .min(axis=1).max())
            rows.append(row)
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 220, "display.float_format", "{:.1f}".format):
        print(df.to_string(index=False))
        cols = [c for c in df.columns if c.endswith("cpu ms")]
        summary = df.groupby("dataset")[cols].mean()
        print("\nfirst_frame per trial, mean CPU ms (best of %d calls per trial):" % args.repeat)
        print(summary.to_string())
        if "before cpu ms" in df and "clean" in summary.index:
            base = summary.loc["clean", "before cpu ms"]
            print(f"\nratio to 'before' on the clean set ({base:.1f} ms): "
                  + ", ".join(f"{ds}/{c[:-7]} {summary.loc[ds, c] / base:.2f}x" for ds in summary.index for c in cols))
    return df


if __name__ == "__main__":
    main()
