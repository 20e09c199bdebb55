"""acqlib's extraction against the paper's released extraction script, on the same raw trials.

    python3 benchmarks/bench_reference.py --reference-script /tmp/refscript/scripts/extract_actions.py [--raw DIR]
        [--work DIR] [--json OUT] [--no-cli] [--baseline-repo DIR [--repeat N]]

The reference script is NOT part of this repository: the user points to a local copy of `scripts/extract_actions.py`
from personalrobotics/corl23_towards_general_food_acquisition. Nothing of its code is here; this file only runs it.

Running it as released needs, on a current stack:
  1. `pip install transformations` (its only non-standard import).
  2. With numpy >= 2: replace the one use of `np.Inf` (in get_deliminating_timestamps) by `np.inf`; numpy 2 removed
     the alias and the script otherwise stops with AttributeError on the first trial.
  3. Also with numpy >= 2 (NEP 50 promotion), for fidelity: in get_blue_range iterate over the colours converted to
     int (e.g. `np.asarray(colors).astype(int)`). Under numpy 1, `r - 1` / `b + 1` of a uint8 centre became int64;
     under numpy 2 they stay uint8, and remove_background's `(blue_lo + blue_hi) / 2` wraps past 255, painting the
     background dark green instead of plate blue (no error, but different k-means clusters and food ellipses).
  4. Headless: nothing to change as long as no --output_img_path is given (its plots are then skipped); this benchmark
     sets MPLBACKEND=Agg anyway. Its CSV goes to <script dir>/../data/action_schema_data.csv, so keep the copy in a
     scratch folder (e.g. /tmp/refscript/scripts/).

What it measures (no --raw: a default-size synthetic dataset is written with `acqlib synth` under --work):
  - reference, per trial, in this process: the script is imported as a module and its own process_trial() is called
    once per trial (time.perf_counter / time.process_time around each call); module-level `args` is set because
    process_trial reads it. Imports and the trial listing are outside the per-trial figure.
  - reference, whole CLI (unless --no-cli): `python3 <script> RAW` as a subprocess, wall and child CPU; its printed
    "Removed" list and output CSV decide which trials it accepted (its hand-listed exclusions live in its __main__).
  - acqlib, whole run: `acqlib run schema_points --workers 1` on a fresh artifact root, wall and child CPU, and each
    stage's wall time from the run manifest.
  - acqlib, per trial, in this process: every extraction stage's run() called on one trial's slice of the tables the
    run wrote (the same slicing the runner does), timed per trial; ingest timed separately per trial from the raw files.
Options: --set STAGE.PARAM=VALUE overrides an acqlib parameter for both acqlib measurements (e.g.
first_frame.image_path=reference runs acqlib's exact, slow image path); --no-cli skips the reference's CLI run;
--baseline-repo DIR (a checkout of the code before a change, e.g. `git worktree add DIR COMMIT`) also times that code's
whole run, alternating with this checkout's (--repeat N times each, in one benchmark run, so shared load affects both
alike), prints both sides' stage times and whether every artifact is sha256-identical.
Agreement: trial-by-trial accept/exclude, the five times in samples at 50 Hz, food frame origin (mm) and yaw, and
every schema column (absolute and relative differences) with the tolerances of the "Correct means measured" list.
Trial_Duration is left out: the reference takes max() over CSV seconds and image stems in ns, so its value is ~1.6e18.
First frames (the issue-15 checks): the reference's plate circle (its own fit_table on the same first images) against
acqlib's `surfaces` (within 3 px in u, v and r), the target food each picked (the same piece: both origins nearest the
same ground-truth piece, or within 10 mm of each other without a ground truth), and, with the synthetic ground truth
(RAW/ground_truth/foods.csv), each one's target origin error and how many pieces each found (--items: the reference's
own remove_background + get_food_bounding_box on every first image, ~1.5 s a trial).
Rotation columns are compared modulo 2 pi; food yaw and the utensil's rotation also as one rotation angle, since
XYZ Euler angles trade X against Z near Y = +-90 deg.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

HZ = 50.0
TIMES = ["Trial_Start_Time", "Action_Start_Time", "Action_Contact_Time", "Action_Extraction_Time", "Action_End_Time"]
FORCES = ["Pre_Grasp_Force_Threshold", "Grasp_Force_Threshold", "Grasp_Torque_Threshold"]
ORIGIN = [f"Food_Reference_Frame_Translation_{a}" for a in "XYZ"]


def tolerance(col: str) -> tuple[float, float]:
    """(absolute, relative) tolerance for a schema column; a value passes if within either."""
    if col in TIMES or col.endswith("_Duration"):
        return 3 / HZ, 0.0                       # 1-3 samples
    if col in FORCES:
        return 0.0, 0.05                         # 5 %
    if "Translation" in col or "Offset" in col:
        return 0.005, 0.0                        # 5 mm
    if "Rotation" in col:
        return np.radians(2.0), 0.0
    if "Linear" in col:
        return 0.005, 0.05                       # 5 mm/s or 5 %
    if "Angular" in col:
        return np.radians(2.0), 0.05
    return 0.0, 0.05


def cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


# ------------------------------------------------------------------ reference

def load_reference(script: Path):
    os.environ.setdefault("MPLBACKEND", "Agg")
    spec = importlib.util.spec_from_file_location("corl23_extract_actions", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.args = argparse.Namespace(verbose=False)  # process_trial reads the CLI's global `args`
    return mod


def reference_per_trial(script: Path, raw: Path) -> pd.DataFrame:
    ref = load_reference(script)
    trials, _ = ref.get_trials(str(raw))
    intr = ref.get_camera_intrinsics(str(raw / "camera_intrinsics.csv"))
    rows = []
    for subj in sorted(trials):
        for food in sorted(trials[subj]):
            for num in sorted(trials[subj][food]):
                w0, c0 = time.perf_counter(), time.process_time()
                err, point, fail = True, None, ""
                try:
                    err, point = ref.process_trial(trials[subj][food][num], subj, food, num, intr, False, None)
                except Exception as e:  # the script raises on some inputs; that is a rejection too
                    fail = f"{type(e).__name__}: {e}"
                row = {"trial_id": f"subject{subj}_{food}/{num}", "ref_wall_s": time.perf_counter() - w0,
                       "ref_cpu_s": time.process_time() - c0, "ref_error": bool(err), "ref_raised": fail}
                if point is not None:
                    row.update(point._asdict())
                rows.append(row)
    return pd.DataFrame(rows)


def reference_cli(script: Path, raw: Path) -> dict:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    c0, w0 = cpu_children(), time.perf_counter()
    out = subprocess.run([sys.executable, str(script), str(raw)], capture_output=True, text=True, env=env)
    wall, cpu = time.perf_counter() - w0, cpu_children() - c0
    removed = re.findall(r"- \((\d+), '([^']+)', (\d+)\)", out.stdout)
    n = len(re.findall(r"^Processing trial", out.stdout, flags=re.M))
    csv = script.resolve().parent.parent / "data" / "action_schema_data.csv"
    return {"wall_s": wall, "cpu_s": cpu, "processed": n, "returncode": out.returncode,
            "removed": sorted(f"subject{p}_{f}/{t}" for p, f, t in removed),
            "csv": pd.read_csv(csv) if csv.exists() and out.returncode == 0 else None, "stderr": out.stderr[-2000:]}


# ------------------------------------------------------------------ acqlib

def acqlib_run(raw: Path, work: Path, sets: list[str], code: Path | None = None) -> dict:
    """`acqlib run schema_points --workers 1` on a fresh artifact root; code: run that checkout's code instead of
    this one's (PYTHONPATH), e.g. the commit before a speed change."""
    data, man = work / "data", work / "man"
    for d in (data, man):
        subprocess.run(["rm", "-rf", str(d)], check=True)
    code = Path(code or Path(__file__).resolve().parents[1]).resolve()
    env = {**os.environ, "PYTHONPATH": str(code)}
    c0, w0 = cpu_children(), time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "schema_points", "--raw", str(raw), "--data",
                    str(data), "--reports", str(work / "reports"), "--manifests", str(man), "--workers", "1",
                    *[x for kv in sets for x in ("--set", kv)]], check=True, capture_output=True, cwd=code, env=env)
    wall, cpu = time.perf_counter() - w0, cpu_children() - c0
    manifest = json.loads(sorted(man.glob("run-*.json"))[-1].read_text())
    stage_s = {s["stage"]: s.get("wall_time_s", 0.0) for s in manifest["stages"] if s.get("ran")}
    return {"wall_s": wall, "cpu_s": cpu, "stage_s": stage_s, "data": data}


def compare_artifacts(a: Path, b: Path) -> list[str]:
    """Relative paths of the files (lock file aside) that differ between two artifact roots, by sha256."""
    import hashlib

    def files(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*")
                if p.is_file() and p.name != "acqlib.lock.json" and not p.name.startswith(".")}
    fa, fb = files(a), files(b)
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


def acqlib_per_trial(raw: Path, data: Path, sets: list[str]) -> pd.DataFrame:
    """Each extraction stage's run() on one trial's slice of the stored tables, and ingest per trial."""
    from stages.common import raw as rawmod
    from pipeline.runner import RunConfig, Runner, parse_override
    overrides: dict = {}
    for kv in sets:
        st, k, v = parse_override(kv)
        overrides.setdefault(st, {})[k] = v
    runner = Runner(RunConfig(data=data, raw=raw, overrides=overrides))
    stages = [s for s in runner.stages if s.name in ("smooth", "first_frame", "segment_time", "exclude",
                                                      "segment_food", "fit_schema")]
    names = {n for s in stages for n in s.inputs}
    tables = {n: runner.catalog.dataset(n).load() for n in names}  # the stored tables and the run's sources
    times: dict[str, dict] = {}
    ingest = runner.by_name["ingest"]
    mod = importlib.import_module(ingest.module)
    for src in rawmod.discover(raw):
        w0, c0 = time.perf_counter(), time.process_time()
        res = mod.run(rawmod.read(src, runner.params(ingest)), runner.params(ingest))
        tid = res["trials"]["trial_id"].iloc[0] if len(res.get("trials", [])) else str(src)
        times[tid] = {"ingest_wall_s": time.perf_counter() - w0, "ingest_cpu_s": time.process_time() - c0}
    groups = {n: (df.groupby("trial_id", sort=False).indices if "trial_id" in df.columns else None)
              for n, df in tables.items()}
    tids = sorted(tables["trials"]["trial_id"])
    for tid in tids:
        t = times.setdefault(tid, {})
        t["extract_wall_s"] = t["extract_cpu_s"] = 0.0
        for st in stages:
            part = {}
            for n in st.inputs:
                if n not in tables:
                    continue
                idx, df = groups[n], tables[n]
                part[n] = df if idx is None else (df.iloc[idx[tid]].reset_index(drop=True) if tid in idx else df.iloc[0:0])
            if tid not in set(part.get(st.fan_out_from, pd.DataFrame({"trial_id": []}))["trial_id"]):
                continue  # the runner would not schedule this trial for this stage
            w0, c0 = time.perf_counter(), time.process_time()
            st.func(part, runner.params(st))
            t[f"{st.name}_s"] = time.perf_counter() - w0
            t["extract_wall_s"] += time.perf_counter() - w0
            t["extract_cpu_s"] += time.process_time() - c0
    return pd.DataFrame([{"trial_id": k, **v} for k, v in sorted(times.items())])


# ------------------------------------------------------------------ agreement

def first_images(trial_dir: Path):
    """(RGB, depth) of a trial's first image pair in the CSV layout, as the reference reads them."""
    import cv2
    stems = sorted(int(f.name.split("_")[0]) for f in trial_dir.iterdir() if f.name[0].isdigit())
    rgb = next(s for s in stems if (trial_dir / f"{s}_rgb.jpg").exists())
    dep = next(s for s in stems if (trial_dir / f"{s}_depth.png").exists())
    return (cv2.cvtColor(cv2.imread(str(trial_dir / f"{rgb}_rgb.jpg")), cv2.COLOR_BGR2RGB),
            cv2.imread(str(trial_dir / f"{dep}_depth.png"), cv2.IMREAD_ANYDEPTH))


def reference_first_frames(script: Path, raw: Path, ids, items: bool) -> pd.DataFrame:
    """The reference's plate circle (fit_table) and, with items, its food ellipse count, per trial."""
    import cv2
    ref = load_reference(script)
    rows = []
    for tid in ids:
        folder, trial = tid.split("/")
        rgb, depth = first_images(raw / folder / trial)
        uv, r, _, _ = ref.fit_table(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), depth)
        row = {"trial_id": tid, "ref_plate_u": uv[0] if uv else np.nan, "ref_plate_v": uv[1] if uv else np.nan,
               "ref_plate_r": r if r else np.nan}
        if items:
            img = ref.remove_background(rgb, image_name=tid, save_process=False)
            k = 4 if "broc" in folder or "jello" in folder else 3
            row["ref_items"] = len(ref.get_food_bounding_box(img, k=k, save_process=False))
        rows.append(row)
    return pd.DataFrame(rows)


def first_frame_checks(ref_t, sp, surfaces, food_frames, ref_ff, truth) -> dict:
    """Plate within 3 px, same target food, origin within 5 mm; with a truth, each side's target error and piece
    counts. Returns the figures; prints where acqlib is better and where worse."""
    m = ref_t.merge(sp[["trial_id"] + ORIGIN], on="trial_id", suffixes=("_ref", "_acq"))
    m = m.merge(surfaces[["trial_id", "plate_u", "plate_v", "plate_r"]], on="trial_id", how="left")
    m = m.merge(ref_ff, on="trial_id", how="left")
    dp = np.maximum.reduce([np.abs(m.plate_u - m.ref_plate_u), np.abs(m.plate_v - m.ref_plate_v),
                            np.abs(m.plate_r - m.ref_plate_r)])
    p_ref = m[[f"{c}_ref" for c in ORIGIN]].to_numpy(float)
    p_acq = m[[f"{c}_acq" for c in ORIGIN]].to_numpy(float)
    d = np.linalg.norm(p_ref - p_acq, axis=1) * 1000
    out = {"trials": len(m), "plate_within_3px": int((dp <= 3).sum()), "plate_max_px": float(np.nanmax(dp)),
           "origin_within_5mm": int((d <= 5).sum()), "origin_median_mm": float(np.median(d))}
    if truth is not None:
        tgt = truth[truth.is_target].set_index("trial_id")
        pieces = {t: g[["x", "y", "z"]].to_numpy(float) for t, g in truth.groupby("trial_id")}
        near = lambda t, p: int(np.argmin(np.linalg.norm(pieces[t] - p, axis=1)))   # noqa: E731
        t_idx = [int(np.flatnonzero(truth[truth.trial_id == t].is_target)[0]) for t in m.trial_id]
        ref_piece = np.array([near(t, p) for t, p in zip(m.trial_id, p_ref)])
        acq_piece = np.array([near(t, p) for t, p in zip(m.trial_id, p_acq)])
        want = tgt.loc[m.trial_id, ["x", "y", "z"]].to_numpy(float)
        e_ref = np.linalg.norm(p_ref - want, axis=1) * 1000
        e_acq = np.linalg.norm(p_acq - want, axis=1) * 1000
        out.update(same_target=int((ref_piece == acq_piece).sum()),
                   ref_target_correct_5mm=int(((ref_piece == t_idx) & (e_ref <= 5)).sum()),
                   acq_target_correct_5mm=int(((acq_piece == t_idx) & (e_acq <= 5)).sum()),
                   ref_target_err_median_mm=float(np.median(e_ref)), acq_target_err_median_mm=float(np.median(e_acq)))
        n_true = truth.groupby("trial_id").size()
        n_acq = food_frames.groupby("trial_id").size().reindex(m.trial_id).fillna(0).to_numpy()
        out["acq_piece_count_right"] = int((n_acq == n_true.loc[m.trial_id].to_numpy()).sum())
        if "ref_items" in m:
            out["ref_piece_count_right"] = int((m.ref_items.to_numpy() == n_true.loc[m.trial_id].to_numpy()).sum())
        worse = m.trial_id[(acq_piece != t_idx) & (ref_piece == t_idx)].tolist()
        better = m.trial_id[(acq_piece == t_idx) & (ref_piece != t_idx)].tolist()
        out.update(acqlib_better_target=better, acqlib_worse_target=worse)
    else:
        out["same_target"] = int((d <= 10).sum())
    out["plate_beyond_3px"] = m.trial_id[~(dp <= 3)].tolist()
    return out


def wrap(a):
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


def agreement(ref: pd.DataFrame, acq: pd.DataFrame, cols: list[str]) -> pd.DataFrame:
    m = ref.merge(acq, on="trial_id", suffixes=("_ref", "_acq"))
    rows = []
    for c in cols:
        a, b = m[f"{c}_ref"].astype(float).to_numpy(), m[f"{c}_acq"].astype(float).to_numpy()
        d = wrap(b - a) if "Rotation" in c else b - a
        ad = np.abs(d)
        rel = ad / np.maximum(np.abs(a), 1e-12)
        atol, rtol = tolerance(c)
        bad = ~((ad <= atol) | (rel <= rtol)) | ~np.isfinite(d)
        unit = 1 / HZ if (c in TIMES or c.endswith("_Duration")) else 1.0
        rows.append({"column": c, "n": len(d), "median_abs": np.nanmedian(ad) / unit, "max_abs": np.nanmax(ad) / unit,
                     "median_rel": np.nanmedian(rel), "max_rel": np.nanmax(rel),
                     "unit": "samples" if unit != 1.0 else "", "beyond_tol": int(bad.sum()),
                     "worst_trial": m["trial_id"].iloc[int(np.nanargmax(ad))] if len(ad) else ""})
    return pd.DataFrame(rows)


def frame_agreement(ref: pd.DataFrame, acq: pd.DataFrame) -> pd.DataFrame:
    from scipy.spatial.transform import Rotation as R
    m = ref.merge(acq, on="trial_id", suffixes=("_ref", "_acq"))
    p_ref = m[[f"{c}_ref" for c in ORIGIN]].to_numpy(float)
    p_acq = m[[f"{c}_acq" for c in ORIGIN]].to_numpy(float)
    rot = [f"Food_Reference_Frame_Rotation_{a}" for a in "XYZ"]
    r_ref = R.from_euler("XYZ", m[[f"{c}_ref" for c in rot]].to_numpy(float))
    r_acq = R.from_euler("XYZ", m[[f"{c}_acq" for c in rot]].to_numpy(float))
    ang = np.degrees((r_ref.inv() * r_acq).magnitude())
    # the utensil's rotation in the food frame, as one rotation (its X/Z Euler angles trade off near Y = +-90 deg)
    ut = [f"Pre_Grasp_Initial_Utensil_Transform_Rotation_{a}" for a in "XYZ"]
    u_ref = R.from_euler("XYZ", m[[f"{c}_ref" for c in ut]].to_numpy(float))
    u_acq = R.from_euler("XYZ", m[[f"{c}_acq" for c in ut]].to_numpy(float))
    yaw = np.degrees(np.abs(wrap(m["Food_Reference_Frame_Rotation_Z_acq"] - m["Food_Reference_Frame_Rotation_Z_ref"])))
    return pd.DataFrame({"trial_id": m["trial_id"], "origin_mm": np.linalg.norm(p_acq - p_ref, axis=1) * 1000,
                         "height_mm": (p_acq[:, 1] - p_ref[:, 1]) * 1000, "rotation_deg": ang, "yaw_deg": yaw,
                         "utensil_rotation_deg": np.degrees((u_ref.inv() * u_acq).magnitude())})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference-script", required=True, type=Path)
    ap.add_argument("--raw", type=Path)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "acqlib-bench-reference")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--no-cli", action="store_true", help="skip the whole-CLI run of the reference")
    ap.add_argument("--items", action="store_true", help="also count the reference's food ellipses per first image")
    ap.add_argument("--baseline-repo", type=Path, help="a checkout of the code before a change: its whole run is timed "
                    "too, alternating with this checkout's (--repeat times each), and its artifacts compared")
    ap.add_argument("--repeat", type=int, default=1, help="whole runs per side with --baseline-repo (default 1)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                    help="acqlib parameter override, as for `acqlib run` (e.g. first_frame.image_path=reference)")
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    raw = a.raw
    if raw is None:
        raw = a.work / "raw"
        if not (raw / "camera_intrinsics.csv").exists():
            subprocess.run(["acqlib", "synth", str(raw)], check=True, capture_output=True)
    pd.set_option("display.width", 200)

    print(f"raw: {raw}\nreference: {a.reference_script}")
    base_runs = []
    if a.baseline_repo:   # before and after, alternating, one right after the other
        runs = []
        for _ in range(max(1, a.repeat)):
            base_runs.append(acqlib_run(raw, a.work / "baseline", a.sets, a.baseline_repo))
            runs.append(acqlib_run(raw, a.work, a.sets))
        run = min(runs, key=lambda r: r["wall_s"])
        differ = compare_artifacts(base_runs[-1]["data"], run["data"])
        print(f"\n== whole run, before ({a.baseline_repo}) and after (this checkout), alternating ==")
        for name, rs in (("before", base_runs), ("after", runs)):
            for r in rs:
                print(f"  {name}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU; " +
                      ", ".join(f"{k} {v:.1f}" for k, v in r["stage_s"].items()))
        print(f"  artifacts: {'all identical' if not differ else f'{len(differ)} differ: {differ}'}")
    else:
        run = acqlib_run(raw, a.work, a.sets)
    from pipeline import catalog
    sp = catalog.load("schema_points", root=run["data"])
    excl = catalog.load("exclusions", root=run["data"])
    acq_t = acqlib_per_trial(raw, run["data"], a.sets)
    ref_t = reference_per_trial(a.reference_script, raw)
    cli = None if a.no_cli else reference_cli(a.reference_script, raw)

    # acceptance
    if cli is not None:
        hand = set(cli["removed"])
    else:  # the reference's hand list lives in its __main__: take acqlib's copy of the paper's list instead
        hand = set(excl.loc[excl["rule"] == "manual", "trial_id"])
        print("(--no-cli: the reference's hand-listed exclusions are taken from acqlib's manual exclusions)")
    ref_ok = set(ref_t.loc[~ref_t.ref_error, "trial_id"]) - hand
    acq_ok = set(sp.trial_id)
    all_ids = sorted(set(ref_t.trial_id) | set(acq_t.trial_id))
    print("\n== acceptance (reference / acqlib) ==")
    reasons = excl.groupby("trial_id")["rule"].apply(lambda r: ",".join(sorted(set(r)))).to_dict()
    for t in all_ids:
        r, q = t in ref_ok, t in acq_ok
        if not (r and q):
            print(f"  {t:28s} ref={'accept' if r else 'exclude':7s} acqlib={'accept' if q else 'exclude':7s} "
                  f"acqlib rule={reasons.get(t, '-')}")
    both = sorted(ref_ok & acq_ok)
    print(f"  accepted by both: {len(both)}; only reference: {sorted(ref_ok - acq_ok)}; only acqlib: "
          f"{sorted(acq_ok - ref_ok)}")

    # values
    ref_rows = ref_t[ref_t.trial_id.isin(both)]
    acq_rows = sp[sp.trial_id.isin(both)]
    cols = [c for c in sp.columns if c in ref_t.columns and c not in ("trial_id", "Trial_Duration")]
    ag = agreement(ref_rows, acq_rows, cols)
    fr = frame_agreement(ref_rows, acq_rows)
    print("\n== agreement on trials both accepted (times/durations in samples at 50 Hz, others in SI) ==")
    print(ag.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"\nfood frame origin distance: median {fr.origin_mm.median():.2f} mm, max {fr.origin_mm.max():.2f} mm, "
          f"beyond 5 mm: {(fr.origin_mm > 5).sum()} (world-up part acqlib - reference: median "
          f"{fr.height_mm.median():.2f} mm)")
    for c in ("yaw_deg", "rotation_deg", "utensil_rotation_deg"):
        print(f"{c}: median {fr[c].median():.2f}, max {fr[c].max():.2f} at {fr.trial_id[fr[c].idxmax()]}, "
              f"beyond 2 deg: {(fr[c] > 2).sum()}")
    if cli is not None and cli["csv"] is not None and len(both):
        c = cli["csv"]
        c["trial_id"] = [f"subject{p}_{f}/{n}" for p, f, n in zip(c.Participant, c.Food, c.Trial)]
        chk = c.merge(ref_t, on="trial_id", suffixes=("", "_inproc"))
        dev = max(float(np.nanmax(np.abs(chk[k] - chk[f"{k}_inproc"]))) for k in TIMES[1:] + FORCES) if len(chk) else 0
        print(f"reference CLI CSV vs in-process calls: {len(chk)} rows, max |diff| over times/forces {dev:.3g}")

    # first frames
    truth_csv = raw / "ground_truth" / "foods.csv"
    truth = pd.read_csv(truth_csv) if truth_csv.exists() else None
    ref_ff = reference_first_frames(a.reference_script, raw, both, a.items)
    ffc = first_frame_checks(ref_rows, acq_rows, catalog.load("surfaces", root=run["data"]),
                             catalog.load("food_frames", root=run["data"]), ref_ff, truth)
    print("\n== first frames (trials both accepted) ==")
    for k, v in ffc.items():
        print(f"  {k}: {v}")

    # speed
    per = ref_t.merge(acq_t, on="trial_id", how="outer").sort_values("trial_id")
    per["acq_total_wall_s"] = per.ingest_wall_s + per.extract_wall_s
    print("\n== per-trial cost (s): reference process_trial vs acqlib stages, 1 worker, in-process ==")
    print(per[["trial_id", "ref_wall_s", "ref_cpu_s", "extract_wall_s", "extract_cpu_s", "ingest_wall_s",
               "acq_total_wall_s"]].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    st_cols = [c for c in per.columns if c.endswith("_s") and c[:-2] in
               ("smooth", "first_frame", "segment_time", "exclude", "segment_food", "fit_schema")]
    print("acqlib per-trial mean by stage (s): " + ", ".join(f"{c[:-2]} {per[c].mean():.4f}" for c in st_cols))
    n = len(per)
    summ = {
        "trials": n,
        "reference_s_per_trial_wall": float(per.ref_wall_s.mean()),
        "reference_s_per_trial_cpu": float(per.ref_cpu_s.mean()),
        "acqlib_extract_s_per_trial_wall": float(per.extract_wall_s.mean()),
        "acqlib_extract_s_per_trial_cpu": float(per.extract_cpu_s.mean()),
        "acqlib_with_ingest_s_per_trial_wall": float(per.acq_total_wall_s.mean()),
        "acqlib_run_wall_s": run["wall_s"], "acqlib_run_cpu_s": run["cpu_s"], "acqlib_stage_s": run["stage_s"],
    }
    stage = run["stage_s"]
    summ["acqlib_run_extract_s_per_trial"] = sum(v for k, v in stage.items() if k != "ingest") / n
    summ["acqlib_run_with_ingest_s_per_trial"] = sum(stage.values()) / n
    if base_runs:
        best = min(base_runs, key=lambda r: r["wall_s"])
        summ.update(baseline_run_wall_s=best["wall_s"], baseline_run_cpu_s=best["cpu_s"],
                    baseline_stage_s=best["stage_s"], baseline_run_wall_s_per_trial=best["wall_s"] / n,
                    baseline_ratio_whole_run_wall=float(per.ref_wall_s.mean()) / (best["wall_s"] / n))
    summ["acqlib_run_wall_s_per_trial"] = run["wall_s"] / n
    summ["ratio_whole_run_wall"] = float(per.ref_wall_s.mean()) / (run["wall_s"] / n)
    if cli is not None:
        summ.update(reference_cli_wall_s=cli["wall_s"], reference_cli_cpu_s=cli["cpu_s"],
                    reference_cli_s_per_trial_cpu=cli["cpu_s"] / max(cli["processed"], 1))
    for k in ("wall", "cpu"):
        summ[f"ratio_extract_{k}"] = summ[f"reference_s_per_trial_{k}"] / max(summ[f"acqlib_extract_s_per_trial_{k}"], 1e-9)
    summ["ratio_with_ingest_wall"] = summ["reference_s_per_trial_wall"] / summ["acqlib_with_ingest_s_per_trial_wall"]
    print("\n== speed ==")
    for k, v in summ.items():
        print(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    if a.json:
        a.json.write_text(json.dumps({"summary": summ, "first_frames": ffc, "agreement": ag.to_dict("records"),
                                      "frames": fr.to_dict("records"), "per_trial": per.to_dict("records")},
                                     indent=1, default=str))


if __name__ == "__main__":
    main()
