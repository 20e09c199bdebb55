"""Stage report_validation: reports/validation.html, the simulated Experiment 1.

It opens with the paper's nine findings (validation_findings): the paper's value, the simulated one with its Wilson
interval, whether it is reproduced, and which part the food models were calibrated on. Then the heat map of success per action x food, best-action bars with Wilson 95% intervals (library vs baselines, like the
paper's Fig. 3 left), coverage as k shrinks, the tables, and the rendered frames of one rollout per food that
rollout_frames made (its best library action, trial 0, re-simulated with the rollouts' seed).
"""
from __future__ import annotations

import html
import json

import numpy as np
import pandas as pd

from stages.common import report, schema
from stages.common.report import plt
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "report_validation",
    "inputs": ["validation_findings", "coverage", "coverage_foods", "coverage_actions", "coverage_by_k", "rollouts",
               "actions", "food_models", "rollout_frames"],
    "outputs": [],
    "files": ["reports/validation.html"],
    "params": {},
    # the limits section names the simulator's settings; the criteria are drawn and named as coverage counted them
    "shared": SIM_SHARED + ["benchmark", "acceptable"],
}


def _label(a: str, ids: dict) -> str:
    """An action's name, with the paper's Cluster ID (its action number) for the paper's medoids."""
    return f"{a} (paper {ids[a]})" if a in ids else a


def _heatmap(cov: pd.DataFrame, actions: list[str], ids: dict) -> bytes:
    m = cov.pivot(index="food", columns="action", values="rate").reindex(columns=actions)
    fig, ax = plt.subplots(figsize=(1 + 0.6 * len(actions), 1 + 0.4 * len(m)))
    im = ax.imshow(m.values, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(actions)), [a if a not in ids else f"{a}\n({ids[a]})" for a in actions], fontsize=8)
    ax.set_yticks(range(len(m)), m.index)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            v = m.values[i, j]
            if np.isfinite(v):
                ax.text(j, i, f"{v:.1f}", ha="center", va="center", fontsize=7, color="w" if v < 0.6 else "k")
    fig.colorbar(im, ax=ax, label="success rate")
    ax.set_title("Success per action x food")
    return report.figure_png(fig)


def _bars(cf: pd.DataFrame, benchmark: float) -> bytes:
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(cf)), 3.5))
    x = np.arange(len(cf))
    for off, tag, color in ((-0.2, "library", "tab:blue"), (0.2, "baseline", "tab:gray")):
        rate = cf[f"{tag}_rate"].to_numpy(float)
        err = np.vstack([rate - cf[f"{tag}_low"].to_numpy(float), cf[f"{tag}_high"].to_numpy(float) - rate])
        ax.bar(x + off, rate, 0.4, yerr=np.clip(np.nan_to_num(err), 0, None), capsize=2, color=color, label=f"best {tag} action")
    ax.axhline(benchmark, color="r", ls="--", lw=1, label=f"user benchmark {benchmark:.0%}")
    ax.set_xticks(x, cf["food"], rotation=45, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (Wilson 95%)")
    ax.legend(fontsize=8, loc="lower left")
    return report.figure_png(fig)


def _by_k(bk: pd.DataFrame, benchmark: float) -> bytes:
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(bk["k"], bk["foods_covered"] / bk["foods"], "o-", label="foods with a >= benchmark action")
    ax.errorbar(bk["k"], bk["best_rate_pooled"], yerr=np.clip([bk["best_rate_pooled"] - bk["pooled_low"],
                                                              bk["pooled_high"] - bk["best_rate_pooled"]], 0, None),
                fmt="s-", capsize=2, label="best-per-food success (pooled)")
    ax.axhline(benchmark, color="r", ls="--", lw=1)
    ax.set_xlabel("k (library size)")
    ax.set_xticks(sorted(int(k) for k in bk["k"]))   # whole actions only
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    return report.figure_png(fig)


def _frames(frames: pd.DataFrame) -> str:
    out = []
    for f in frames.to_dict("records"):
        outcome = "success" if f["success"] else html.escape(f["failure"])
        out.append(f"<p><b>{html.escape(f['food'])}</b>, action {html.escape(f['action'])}, trial {int(f['trial'])}: "
                   f"{outcome} ({html.escape(f['labels'])})<br>{report.img_tag(f['png'], f['food'])}</p>")
    return "\n".join(out)


def _scroll(inner: str) -> str:
    return f'<div style="overflow-x:auto">{inner}</div>'


def _ci(rate, lo, hi) -> str:
    return "" if not np.isfinite(rate) else f"{rate:.0%} [{lo:.0%}, {hi:.0%}]"


def _findings(fnd: pd.DataFrame) -> str:
    if not len(fnd):
        return "<p>No findings (no rollouts).</p>"
    yes = fnd["reproduced"] == "yes"
    applicable = fnd["reproduced"] != "n/a"
    cal = fnd["basis"].str.contains("calibrated on")
    pred_only = fnd["basis"] == "prediction"
    basis = (f"All {int(pred_only.sum())} are predictions: no robot outcome entered the food models, whose only "
             "fitted constant (the arm's compliance) comes from the demonstrations' recorded forces."
             if not cal.any() else
             f"Of the {int(pred_only.sum())} that are predictions only (never an input to the food models), "
             f"{int((yes & pred_only).sum())} reproduced; of the {int(cal.sum())} that rest partly on the baseline "
             f"outcomes the optional outcome calibration fitted (3, 4, 5; their library parts are predictions), "
             f"{int((yes & cal).sum())}.")
    intro = (f"<p><b>{int(yes.sum())} of {int(applicable.sum())}</b> findings of the paper's Experiment 1 "
             f"(Sec. 5.2) reproduced. {basis} A rate is the best action's successes out of its trials, with a "
             f"Wilson 95% interval.</p>")
    t = fnd.rename(columns={"why_not": "why not"})
    # a fixed table id: pandas' Styler otherwise draws a random one, and the page would differ run to run
    style = t.style.set_uuid("findings").hide(axis="index").map(
        lambda v: {"yes": "background:#cfc", "no": "background:#fcc"}.get(v, ""), subset=["reproduced"])
    return intro + _scroll(style.to_html(table_attributes='class="tbl"'))


def _in_food_motion(r: pd.DataFrame, cov: pd.DataFrame, actions: pd.DataFrame, params: dict) -> str:
    """How much of the library actions' grasp (the demonstrated in-food motion) the simulation ran, and why."""
    if not len(cov):
        return ""
    library = set(cov.loc[cov["kind"] != "baseline", "action"])
    g = r.loc[r["action"].isin(library), "grasp_done"].dropna()
    if not len(g):
        return ""
    lib = actions[actions["action"].isin(library)]
    # the grasp's downward travel: the approach frame's Z is the food frame's (up)
    down = -1000.0 * (pd.to_numeric(lib[schema.GRASP_LINEAR[2]], errors="coerce")
                      * pd.to_numeric(lib["Grasp_Duration"], errors="coerce")).dropna()
    plate = r.loc[r["action"].isin(library), "peak_plate_force"]
    k = float(params.get("sim_plate_stiffness", 10000.0))   # the factor the fork meets is measured, not constant
    arm = float(params.get("sim_arm_stiffness", 0.0))
    return (f"<p><b>In-food motion.</b> Of the {len(g)} library rollouts with a grasp, {int((g >= 1).sum())} ran it "
            f"to its end; a median {g.median():.0%} of the demonstrated in-food motion ran before its force or "
            "torque threshold ended it (the paper sets the grasp thresholds to 50% of the demonstration's peak). "
            + (f"The library's grasps command the fork a median {down.median():.0f} mm down from where the approach "
               f"ended, which is mostly on the plate (a median peak plate force of {plate.median():.0f} N). "
               if len(down) and len(plate) else "")
            + (f"The fork meets the plate much stiffer than sim_plate_stiffness ({k:.0f} N/m), which applies at "
               "each of the tines' contact points (65-80 kN/m at the default 10000 N/m, measured for VS and TV), "
               "through a rigid drive: at the default a 30 N threshold is reached within "
               "a millimetre or two. In the demonstrations the fork travelled that far "
               "with at most twice the threshold's force, so their fork and hand yielded far more. "
               "sim_arm_stiffness puts a compliance in series with every contact."
               if arm <= 0 else f"The arm yields with sim_arm_stiffness = {arm:.0f} N/m in series with every "
               "contact.") + "</p>")


def _limits(fm: pd.DataFrame, actions: pd.DataFrame, params: dict) -> str:
    """What the simulation does not reproduce, read from the food models and the actions as run: the mechanisms
    the physics here simplifies, each with the figure it rests on."""
    items = []
    models = {r["food"]: json.loads(r["params_json"]) for r in fm.to_dict("records")}
    lib = actions[actions["kind"] != "baseline"] if "kind" in actions else actions
    xyz = lib[schema.INITIAL_TRANSLATION].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    off_vertical = np.degrees(np.arctan2(np.hypot(xyz[:, 0], xyz[:, 1]), xyz[:, 2]))
    min_mass = 1e6 * float(params.get("sim_min_mass", 0.0002))   # mg
    for food, m in sorted(models.items()):
        if m.get("form") == "piece" and m.get("shape") == "sphere":
            angle = float(np.degrees(np.arctan(float(m["friction"]))))
            steep = int((off_vertical > angle).sum())
            items.append(f"{food}: a round piece pushed through its plate contact slides once the push is more than "
                         f"{angle:.0f} degrees off vertical (its friction angle on the plate, food-plate friction "
                         f"{m['friction']}); {steep} of the {len(lib)} library actions start at a steeper angle, "
                         "and the robot's aim (the mask's centre at its mean depth plus the action's pre_offset) "
                         "decides whether their line meets the piece head-on or at its flank. What holds a real one "
                         "on the plate (a flattened contact patch, a tine tip catching its surface) is not modelled.")
        # a continuous food modelled as clusters (spheres); a noodle (capsule) is the paper's own 200 mg example
        if m.get("form") == "particles" and m.get("shape") == "sphere" and 1e6 * float(m["mass"]) >= min_mass:
            items.append(f"{food}: one cluster ({1e6 * float(m['mass']):.0f} mg) already reaches the "
                         f"{min_mass:.0f} mg a success needs, so any action that brings up one cluster succeeds; "
                         "compare the acquired mass, not the rate.")
        if m.get("sheet"):
            items.append(f"{food}: the leaf is caught when tines sliding across it (at least sim_wedge_speed at the "
                         f"contact) press on it sideways with its wedge force "
                         f"({float(m.get('wedge_force', 0.0)):.2f} N) for {1000 * float(m.get('wedge_travel', 0.0)):.0f}"
                         " mm of travel, which gathers it into a fold; a straight press, or the slide of a tilted "
                         "press ending on the plate, does not catch it. The leaf's curl, which lets real tines slip "
                         "over it, is not modelled.")
    if params.get("sim_pierce_rule", "cone") == "cone":
        items.append(f"A tine breaks in only where its tip meets the food within "
                     f"{np.degrees(float(params.get('sim_pierce_cone', np.radians(60)))):.0f} degrees of its axis "
                     "(sim_pierce_cone, an estimate): the side of a tine never pierces.")
    if params.get("sim_cut_slots", True):
        items.append("Tines moving edgewise through a pierced piece cut it: a load back along their path frees them "
                     "(sim_cut_slots). The cut frees the tines; it never parts the piece in two.")
    clamp = "PyBullet clamps each of the constraint's rows (world x, y, z and three turns) at that one limit"
    if params.get("sim_grip_coulomb", True):
        items.append("A pierced piece hangs on one constraint whose limit follows the load's direction: along the "
                     "tines, friction (hold_per_cm, plus the tine-food friction of the load pressing across them); "
                     "across them, the material's strength (lateral_per_cm). A piece slips along the tines only, "
                     f"until the load across tears it (sim_grip_coulomb). {clamp}, set from the last step's load "
                     "(README, The grip).")
    else:
        items.append("A pierced piece hangs on one constraint whose limit is set each step for the last step's "
                     "load: the friction along the tines (hold_per_cm) or the strength across them "
                     "(lateral_per_cm), and a slip lets it move every way (sim_grip_coulomb off). "
                     f"{clamp}, so a load that turns meets the limit of its previous direction (README, The grip).")
    items.append("Not modelled: a food deforming beyond its contact compliance (a pressed leaf or grain sinks into "
                 "the plate's soft contact instead), a leaf's curl and wrinkles, juice and adhesion, a piece cut "
                 "apart anywhere but at its part bond, and the arm's dynamics beyond sim_arm_stiffness.")
    return ("<p>Read from this run's food models and actions; the README has the measurements behind them.</p><ul>"
            + "".join(f"<li>{html.escape(x)}</li>" for x in items) + "</ul>")


def _calibration(fm: pd.DataFrame) -> str:
    rows = []
    for r in fm.sort_values("food").to_dict("records"):
        c = json.loads(r["params_json"]).get("calibration")
        if c:
            rows.append({"food": r["food"], "observed (baselines)": c.get("observed", ""),
                         "hold factor": c.get("hold"), "pierce factor": c.get("pierce"),
                         "simulated, hand-set": c.get("simulated_prior"),
                         "simulated, fitted": c.get("simulated_fitted"), "residual": c.get("residual")})
    if not rows:
        return ("<p>No outcome was fitted: the food models are the hand-set physical values of foods.toml, and "
                "the one fitted constant, the arm's compliance at the fork tip (sim_arm_stiffness), comes from the "
                "demonstrations' recorded forces (stages/common/sim/force_fit.py: the human schema points replayed "
                "on their own foods, their simulated grasp peaks matched to the recorded ones). The outcome "
                "calibration on the paper's baseline results stays an option "
                "(<code>acqlib run calibrate</code>, then "
                "<code>--set food_models.outcome_calibration=true</code>), reported separately.</p>")
    fitted = {r["food"] for r in rows}
    rest = sorted(set(fm["food"]) - fitted)
    return ("<p>Fitted by <code>python3 -m stages.calibrate</code> to the paper's baseline outcomes only (Sec. 5.2: "
            "the best of VS, TV, TA per food): per food a factor on the hand-set hold strength (hold_per_cm, "
            "lateral_per_cm) and one on the break-in force (pierce_force, a sheet's wedge_force), within a factor of "
            "3 of the hand-set values; simulated = the best baseline's rate over the same seeded trials. Nothing the "
            "paper says about its human-informed actions was an input: every library result is a prediction."
            + (f" Not observed, so hand-set: {', '.join(rest)}." if rest else "") + "</p>"
            + _scroll(report.table_html(pd.DataFrame(rows))))


def _foods_table(cf: pd.DataFrame, ids: dict, bench: float) -> str:
    t = pd.DataFrame({
        "food": cf["food"],
        "best library action": [_label(a, ids) if a else "" for a in cf["library_action"]],
        "library success": [_ci(*v) for v in zip(cf["library_rate"], cf["library_low"], cf["library_high"])],
        "best baseline": cf["baseline_action"],
        "baseline success": [_ci(*v) for v in zip(cf["baseline_rate"], cf["baseline_low"], cf["baseline_high"])],
        f"library >= {bench:.0%}": cf["library_reaches_benchmark"],
        "library >= baseline": cf["library_at_least_baseline"]})
    return _scroll(report.table_html(t))


def _actions_table(ca: pd.DataFrame, ids: dict, bench: float, acceptable: float) -> str:
    t = pd.DataFrame({"action": [_label(a, ids) for a in ca["action"]], "kind": ca["kind"],
                      "best rate": [f"{v:.0%}" for v in ca["best_rate"]],
                      "foods at the best rate": [s.replace(",", ", ") for s in ca["best_foods"]],
                      f"foods >= {bench:.0%}": ca["n_foods_benchmark"],
                      f"foods >= {acceptable:.0%}": ca["n_foods_acceptable"],
                      "best library action for": [s.replace(",", ", ") for s in ca["best_library_action_for"]]})
    return _scroll(report.table_html(t))


def run(tables, params):
    cov, cf, ca, bk = (tables[k] for k in ("coverage", "coverage_foods", "coverage_actions", "coverage_by_k"))
    actions = tables["actions"]["action"].tolist()
    ids = {a: int(i) for a, i in zip(ca["action"], ca["paper_action"]) if pd.notna(i)} if len(ca) else {}
    bench = float(params["benchmark"])
    foods_only = cf[cf["food"] != "(all)"]
    allrow = cf[cf["food"] == "(all)"]
    summary = ""
    if len(allrow):
        a = allrow.iloc[0]
        summary = (f"<p>Best library action per food, pooled: {a['library_rate']:.1%} "
                   f"[{a['library_low']:.1%}, {a['library_high']:.1%}] (n = {int(a['library_n'])}); best baseline per "
                   f"food: {a['baseline_rate']:.1%} [{a['baseline_low']:.1%}, {a['baseline_high']:.1%}]. "
                   f"Foods reaching {bench:.0%} with a library action: {int(foods_only['library_reaches_benchmark'].sum())}"
                   f" of {len(foods_only)}. Actions reaching {bench:.0%} on some food: "
                   f"{int(ca[ca['kind'] != 'baseline']['reaches_benchmark'].sum())} of "
                   f"{int((ca['kind'] != 'baseline').sum())}.</p>")
    r = tables["rollouts"]
    fail = r[~r["success"].astype(bool)].groupby(["food", "failure"]).size().unstack(fill_value=0).reset_index()
    sections = [
        ("Findings: the paper's Experiment 1 against the simulation", _findings(tables["validation_findings"])
         + _in_food_motion(r, cov, tables["actions"], params)),
        ("What this simulation does not reproduce", _limits(tables["food_models"], tables["actions"], params)),
        ("Calibration: what the food models were fitted to", _calibration(tables["food_models"])),
        ("Summary", summary + "<p>Simulated (PyBullet) Experiment 1: every action on every food, "
                              f"{int(r.groupby(['action', 'food']).size().max()) if len(r) else 0} trials each.</p>"),
        ("Success per action x food", "<p>Columns: action (the paper's action number for its medoids).</p>"
         + report.img_tag(_heatmap(cov, actions, ids), "heat map")),
        ("Best action per food: library vs baselines", report.img_tag(_bars(cf, bench), "best bars")
         + _foods_table(cf, ids, bench)),
        ("Actions", _actions_table(ca, ids, bench, float(params["acceptable"]))),
        ("Coverage as the library shrinks", (report.img_tag(_by_k(bk, bench), "by k") if len(bk) else "")
         + _scroll(report.table_html(bk.drop(columns=["actions"], errors="ignore")))),
        ("Failures (SCONE classes)", _scroll(report.table_html(fail))),
    ]
    if len(tables["rollout_frames"]):
        sections.append(("Rendered rollouts (start | contact | grasp | extraction | after hold)",
                         _frames(tables["rollout_frames"])))
    sections.append(("Coverage table", _scroll(report.table_html(cov))))
    return {"files": {"reports/validation.html": report.page("Validation in simulation", sections, params)}}
