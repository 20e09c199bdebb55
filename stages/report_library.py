"""HTML report of the clustering: elbow curve, each medoid's fork path in the food frame, cluster sizes, food x action."""
from __future__ import annotations

import html

import numpy as np
import pandas as pd

from stages.common.report import figure_png, img_tag, page, plt, table_html
from stages.common.schema import forward_path

REPORT_PATH = "reports/library.html"

STAGE = {
    "name": "report_library",
    "inputs": ["elbow", "medoids", "assignments", "schema_points"],
    "outputs": [],
    "files": [REPORT_PATH],
    "params": {
        "fork_axis_length": 0.02,   # m, length of the drawn handle direction
    },
    "shared": ["path_steps"],
    "versions": ["matplotlib"],
}

PHASES = [("approach", "tab:blue"), ("grasp", "tab:red"), ("extraction", "tab:green")]


def elbow_figure(elbow: pd.DataFrame) -> bytes:
    fig, ax = plt.subplots(figsize=(9, 4))
    for method, g in elbow.groupby("method", sort=True):
        ax.plot(g["k"], g["inertia"], marker=".", label=f"k-medoids ({method})")
    chosen = elbow[elbow["chosen"].astype(bool)]
    if len(chosen) and found_elbow(chosen):
        ax.scatter(chosen["k"], chosen["inertia"], s=120, facecolors="none", edgecolors="k", zorder=3,
                   label=f"elbow k = {int(chosen['k'].iloc[0])}")
    elif len(chosen):   # no knee: the k used is marked as what it is, never circled as an elbow
        ax.scatter(chosen["k"], chosen["inertia"], s=80, marker="x", color="tab:red", zorder=3,
                   label=f"no elbow found: k = {int(chosen['k'].iloc[0])} used ({chosen['chosen_by'].iloc[0]})")
    ax.set_xlabel("k")
    ax.set_ylabel("inertia (sum of distances, standardised)")
    ax.grid(True, which="both", alpha=0.4)
    ax.legend()
    return figure_png(fig)


def found_elbow(chosen: pd.DataFrame) -> bool:
    """Whether the chosen k is a knee the sweep found (kneedle), not a fallback."""
    return len(chosen) > 0 and str(chosen["chosen_by"].iloc[0]) == "kneedle"


def elbow_summary(chosen: pd.DataFrame) -> str:
    """The chosen k in words: an elbow found, or no elbow and which k was used instead."""
    if not len(chosen):
        return ""
    k, by, method = int(chosen["k"].iloc[0]), str(chosen["chosen_by"].iloc[0]), str(chosen["method"].iloc[0])
    if found_elbow(chosen):
        return f"<p>Chosen k = {k} (elbow found by kneedle, method {html.escape(method)}).</p>"
    return (f"<p><b>No elbow found</b>: the inertia curve has no knee kneedle detects, so k = {k} was used "
            f"({html.escape(by)}: the sweep's smallest k, method {html.escape(method)}). The library below is not "
            f"an elbow's; more demonstrations, or <code>--set cluster.k=N</code>, choose k.</p>")


def paths_figure(medoids: pd.DataFrame, steps: int, axis_len: float) -> bytes:
    n = len(medoids)
    cols = min(4, max(n, 1))
    rows = int(np.ceil(n / cols))
    fig = plt.figure(figsize=(4 * cols, 3.6 * rows))
    for i, (_, m) in enumerate(medoids.iterrows()):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        fp = forward_path(m, np.eye(4), steps=steps)
        pos = fp["poses"][:, :3, 3] * 1000.0  # mm: short, readable tick labels
        for ph, (label, colour) in enumerate(PHASES):
            # Each phase starts from the last pose of the previous one, so the drawn path is continuous.
            idx = np.flatnonzero(fp["phase"] == ph)
            idx = np.concatenate([[max(idx[0] - 1, 0)], idx]) if ph else idx
            ax.plot(*pos[idx].T, color=colour, label=label)
        # Handle direction (utensil +Z, from the tip) at the start and at contact shows the orientation.
        for j in (0, steps):
            tip, z = pos[j], fp["poses"][j, :3, 2]
            ax.plot(*np.stack([tip, tip + 1000.0 * axis_len * z]).T, color="k", lw=1)
        ax.scatter([0], [0], [0], color="orange", s=30)  # food origin
        # A cube around the path (and the food origin): equal scale on all axes so tilts read true.
        span = np.vstack([pos, np.zeros((1, 3))])
        centre, half = (span.max(0) + span.min(0)) / 2, max(np.ptp(span, axis=0).max() / 2, 1.0) * 1.05
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(f"A{int(m['action_id'])}  (n={int(m['size'])})", fontsize=9)
        from matplotlib.ticker import MaxNLocator
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(3, integer=True))  # three whole-mm ticks per axis, never crowded
        ax.set_xlabel("x (mm)", fontsize=7, labelpad=-2), ax.set_ylabel("y (mm)", fontsize=7, labelpad=-2)
        ax.set_zlabel("z (mm)", fontsize=7, labelpad=-2)
        ax.tick_params(labelsize=7, pad=0)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return figure_png(fig)


def sizes_figure(medoids: pd.DataFrame) -> bytes:
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar([f"A{int(a)}" for a in medoids["action_id"]], medoids["size"])
    ax.set_ylabel("demonstrations")
    return figure_png(fig)


def run(tables, params):
    p = params
    elbow, medoids = tables["elbow"], tables["medoids"].sort_values("action_id")
    assignments, points = tables["assignments"], tables["schema_points"]
    sections = []
    if len(elbow):
        chosen = elbow[elbow["chosen"].astype(bool)]
        summary = elbow_summary(chosen)
        at_k = elbow[elbow["k"].isin(chosen["k"])][["method", "k", "inertia"]] if len(chosen) else elbow.iloc[:0]
        sections.append(("Elbow", summary + img_tag(elbow_figure(elbow), "elbow") + table_html(at_k)))
    else:
        sections.append(("Elbow", "<p>No sweep: too few schema points.</p>"))
    if len(medoids):
        sections.append(("Medoid fork paths (food frame)",
                         "<p>Tip path from the initial utensil pose: approach (blue), grasp (red), extraction (green); "
                         "black = handle direction at start and contact; orange = food origin.</p>"
                         + img_tag(paths_figure(medoids, int(p["path_steps"]), float(p["fork_axis_length"])),
                                   "medoid paths")))
        cols = ["action_id", "source_trial_id", "size", "inertia", "foods"]
        sections.append(("Cluster sizes", img_tag(sizes_figure(medoids), "cluster sizes")
                         + table_html(medoids[[c for c in cols if c in medoids]])))
        food = assignments.merge(points[["trial_id", "Food"]].drop_duplicates("trial_id"), on="trial_id", how="left")
        table = pd.crosstab(food["Food"], "A" + food["action_id"].astype(int).astype(str))
        table = table[sorted(table.columns, key=lambda c: int(c[1:]))]
        table["total"] = table.sum(axis=1)
        table = table.rename_axis(index="food", columns=None).reset_index()
        sections.append(("Food x action counts", table_html(table, float_format="{:.0f}".format)))
    else:
        sections.append(("Medoids", "<p>No medoids.</p>"))
    return {"files": {REPORT_PATH: page("Action library: clustering", sections, params)}}
