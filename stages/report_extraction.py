"""Report of the extraction: how many trials each rule excluded, and for a sample of trials the recorded fork-tip
path (x, y, z, rx, ry, rz against time) with the four times marked and the path the fitted schema point predicts
when it is re-run forward (stages.common.schema.forward_path) - the check the paper's authors made per trial.

Files: reports/extraction/index.html (self-contained: every figure is embedded, and links to its PNG) and
reports/extraction/{subject}_{food}_{trial}.png per sampled trial (the trial id made file-name safe and bounded by
stages.common.report.safe_name; every name that reaches HTML is escaped). The sample is `sample` trials of schema_points drawn with `seed` (an int), or an explicit list of
trial ids. The exclusion summary uses an "exclusions" table when the runner supplies one (the join of every stage's
exclusion rows); without it the report still counts how many trials reached each step.
"""
from __future__ import annotations

import hashlib
import html

import numpy as np
import pandas as pd

from stages.common import frames, schema
from stages.common.report import figure_png, img_tag, page, plt, safe_name, table_html

INDEX = "reports/extraction/index.html"

STAGE = {
    "name": "report_extraction",
    "inputs": ["trials", "smoothed_poses", "segments", "accepted", "schema_points", "exclusions"],
    "outputs": [],
    "files": [INDEX, "reports/extraction/*.png"],  # the page and one figure per sampled trial
    "params": {
        "sample": 6,                   # how many accepted trials to draw (or a list of trial ids)
    },
    "kinds": {"sample": ["int", "list"]},  # how many trials, or which
    "shared": ["sample_seed", "path_steps", "continuity_threshold"],
}

AXES = [("x", "x (m)"), ("y", "y, height (m)"), ("z", "z (m)"), ("rx", "rx (rad)"), ("ry", "ry (rad)"),
        ("rz", "rz (rad)")]
TIMES = [("Action_Start_Time", "start", "tab:red"), ("Action_Contact_Time", "contact", "tab:green"),
         ("Action_Extraction_Time", "extraction", "tab:blue"), ("Action_End_Time", "end", "k")]


def predicted_path(row, steps: int, threshold: float) -> pd.DataFrame:
    """The schema point run forward: time (s since trial start) and x, y, z, rx, ry, rz of every predicted pose."""
    T_food = schema.food_transform([row[c] for c in schema.FOOD_FRAME_COLUMNS[:3]],
                                   [row[c] for c in schema.FOOD_FRAME_COLUMNS[3:]])
    fp = schema.forward_path(row, T_food, steps=steps)
    s, c = float(row["Action_Start_Time"]), float(row["Action_Contact_Time"])
    frac = np.arange(1, steps + 1) / steps
    t = np.concatenate([s + (c - s) * np.linspace(0, 1, steps + 1), c + float(row["Grasp_Duration"]) * frac,
                        c + float(row["Grasp_Duration"]) + float(row["Extraction_Duration"]) * frac])
    e = frames.xyz_euler(frames.rotation_of(fp["poses"]))
    e[:, 0] = frames.unwrap_jumps(e[:, 0], threshold)
    e[:, 2] = frames.unwrap_jumps(e[:, 2], threshold)
    p = fp["poses"][:, :3, 3]
    return pd.DataFrame({"t": t, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "rx": e[:, 0], "ry": e[:, 1], "rz": e[:, 2]})


def trial_figure(tid: str, poses: pd.DataFrame, t0: float, row, params: dict) -> bytes:
    pred = predicted_path(row, params["path_steps"], params["continuity_threshold"])
    t = poses["t"].to_numpy(dtype=float) - t0
    fig, axes = plt.subplots(2, 3, figsize=(15, 7), sharex=True)
    for ax, (col, label) in zip(axes.ravel(), AXES):
        raw = poses[f"raw_{col}"].to_numpy(dtype=float)
        pr = pred[col].to_numpy(dtype=float)
        if col in ("rx", "rz"):  # draw angles on the smoothed curve's branch (they differ by whole turns only)
            raw = frames.unwrap_jumps(raw, params["continuity_threshold"])
            near = np.interp(pred["t"].iloc[0], t, poses[col].to_numpy(dtype=float))
            pr = pr + 2 * np.pi * np.round((near - pr[0]) / (2 * np.pi))
        ax.plot(t, raw, c="tab:blue", alpha=0.4, lw=1, label="recorded")
        ax.plot(t, poses[col], c="k", lw=1.2, label="smoothed")
        ax.plot(pred["t"], pr, c="tab:red", ls="--", lw=1.5, label="schema point, re-run")
        for key, name, colour in TIMES:
            ax.axvline(float(row[key]), c=colour, ls=":", lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("s since trial start")
    # One legend for the whole figure: the three paths and the four segment times (dotted lines).
    from matplotlib.lines import Line2D  # with the figure (see report.plt)
    handles = [Line2D([], [], c="tab:blue", alpha=0.4, lw=1, label="recorded"),
               Line2D([], [], c="k", lw=1.2, label="smoothed"),
               Line2D([], [], c="tab:red", ls="--", lw=1.5, label="schema point, re-run")]
    handles += [Line2D([], [], c=colour, ls=":", lw=1.5, label=f"{name} ({float(row[key]):.2f} s)")
                for key, name, colour in TIMES]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9, frameon=False,
               bbox_to_anchor=(0.5, -0.02))
    fig.suptitle(f"{printable(tid)}: recorded and re-run fork-tip path")
    fig.subplots_adjust(bottom=0.12)
    return figure_png(fig)


def printable(text, limit: int = 120) -> str:
    """A name from disk or metadata as figure text: control characters (NUL, ...) shown as '?', bounded length."""
    text = "".join(c if c.isprintable() else "?" for c in str(text))
    return text if len(text) <= limit else text[:limit - 3] + "..."


def file_names(ids: list[str]) -> dict[str, str]:
    """trial id -> PNG file name: safe_name of the id, made unique with a short hash when two ids collide."""
    out, used = {}, set()
    for tid in ids:
        name = safe_name(str(tid).replace("/", "_"))
        if name in used:
            name = safe_name(f"{name}-{hashlib.sha256(str(tid).encode()).hexdigest()[:8]}")
        used.add(name)
        out[tid] = f"{name}.png"
    return out


def pick(ids: list[str], sample, seed: int) -> list[str]:
    if isinstance(sample, (list, tuple)):
        return [i for i in sample if i in set(ids)]
    n = min(int(sample), len(ids))
    return sorted(np.random.default_rng(seed).choice(sorted(ids), size=n, replace=False).tolist()) if n else []


def summary(tables: dict) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    steps = pd.DataFrame([
        {"step": "ingested trials", "trials": tables["trials"]["trial_id"].nunique()},
        {"step": "segmented (segment_time)", "trials": tables["segments"]["trial_id"].nunique()},
        {"step": "accepted (exclude)", "trials": tables["accepted"]["trial_id"].nunique()},
        {"step": "schema points (fit_schema)", "trials": tables["schema_points"]["trial_id"].nunique()},
    ])
    exc = tables.get("exclusions")
    if exc is None or exc.empty:
        return steps, None
    exc = exc[exc["trial_id"].astype(str) != ""]   # trial rows only (a food or a plan key is not a trial)
    if exc.empty:
        return steps, None
    keys = [k for k in ("stage", "rule") if k in exc.columns]
    by_rule = exc.groupby(keys, sort=False)["trial_id"].nunique().rename("trials").reset_index()
    return steps, by_rule


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict:
    points = tables["schema_points"].set_index("trial_id", drop=False)
    trials = tables["trials"].set_index("trial_id", drop=False)
    steps, by_rule = summary(tables)
    sections = [("Trials through the extraction", table_html(steps))]
    if by_rule is not None:
        sections.append(("Exclusions by rule (trials)", table_html(by_rule)))
    seg = tables["segments"].set_index("trial_id", drop=False)
    files = {}
    chosen = pick(points.index.tolist(), params["sample"], params["sample_seed"])
    poses = tables["smoothed_poses"]
    figs = []
    names = file_names(chosen)
    for tid in chosen:  # a handful of figures, not a loop over samples
        png = trial_figure(tid, poses[poses["trial_id"] == tid].sort_values("i"), float(trials.loc[tid, "t_start"]),
                           points.loc[tid], params)
        files[f"reports/extraction/{names[tid]}"] = png
        note = seg.loc[tid, "warnings"] if tid in seg.index else ""
        href = html.escape(names[tid], quote=True)
        figs.append(f"<h3>{html.escape(printable(tid))}</h3><p>{html.escape(printable(note, 2000))}</p>"
                    f'<p><a href="{href}">{href}</a> (full size)</p><a href="{href}">{img_tag(png, printable(tid))}</a>')
    if len(chosen):
        cols = ["trial_id", "start", "contact", "extraction", "end", "start_rule", "contact_rule", "warnings"]
        shown = seg.loc[[t for t in chosen if t in seg.index], cols].copy()
        shown["trial_id"] = shown["trial_id"].map(printable)  # to_html escapes markup but keeps control characters
        sections.append(("Segments of the sampled trials", table_html(shown)))
    sections.append(("Recorded and re-run fork-tip paths", "\n".join(figs) or "<p>no schema points</p>"))
    files[INDEX] = page("acqlib extraction", sections, params)
    return {"files": files}
