"""The paper's Experiment 1 (Sec. 5.2) as checkable findings, and its Cluster IDs for its medoids.

paper_ids: an action whose clustering features (those the robot profile does not adjust) equal a row of the paper's
medoid file (kmedoids_centers_k_11.csv) gets that row's Cluster ID, the action number the paper's text uses ("action 9, the cutting motion").

findings: the nine findings, each with the paper's value, the simulated value (Wilson 95% where it is a rate), the
test applied and whether it holds. By default no outcome enters the food models, so every finding is a prediction;
with the optional outcome calibration (stages/calibrate.py, on the shipped baseline table) the baseline parts are
marked "calibrated on".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from stages import reference
from stages.common import schema
from stages.common.sim.settings import ROBOT_COLUMNS

FIRM = ["carrot", "grape", "strawberry", "banana", "broccoli"]
CONTACT = ["sandwich", "fries", "noodles", "rice"]
IMPOSSIBLE = ["jello", "spinach"]
OPTIMAL = {"spinach": 0, "carrot": 1, "banana": 2, "strawberry": 3, "mashed_potatoes": 6, "jello": 8, "sandwich": 10}
CUTTING = 9
FAILURE_CLASSES = ["spill", "insufficient food", "failed attempt", "collision", "other"]   # SCONE's failure modes


def paper_ids(actions: pd.DataFrame, tol: float = 1e-9) -> dict:
    """action name -> the paper's Cluster ID, for the actions that are the paper's medoids."""
    med = pd.read_csv(reference.path("kmedoids_centers_k_11.csv"), index_col=0)
    # the features the robot profile leaves alone (it sets torque thresholds, zeroes small grasp rotations and
    # retimes the twists), so a library exported with library.profile=robot is matched too
    altered = set(ROBOT_COLUMNS) | {c for lin, ang, dur in schema.TWISTS for c in (*lin, *ang, dur)}
    feats = [c for c in med.columns if c != "Cluster ID" and c not in altered]
    if not set(feats) <= set(actions.columns):
        return {}
    ref = med[feats].to_numpy(float)
    out = {}
    for name, row in zip(actions["action"], actions[feats].to_numpy(float)):
        d = np.abs(ref - row).max(axis=1) / np.maximum(1.0, np.abs(ref).max(axis=1))
        i = int(np.argmin(d))
        if d[i] <= tol:
            out[name] = int(med["Cluster ID"].iloc[i])
    return out


def _jello_drop(cov: pd.DataFrame, bk: pd.DataFrame) -> str:
    """Where jello's last acquiring library action leaves as k shrinks (the paper's reason for losing coverage)."""
    jel = cov[(cov["food"] == "jello") & (cov["kind"] != "baseline") & (cov["successes"] > 0)]
    if not len(jel) or not len(bk):
        return ""
    gone = [int(k) for k, acts in zip(bk["k"], bk["actions"]) if not set(jel["action"]) & set(str(acts).split(","))]
    best = float(jel["rate"].max())
    return (f"; jello's only acquiring action(s) {', '.join(jel['action'])} (best {best:.0%}) leave at k = {max(gone)}"
            if gone else "")


def _pct(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.0%}"


def _ci(rate, lo, hi) -> str:
    return "n/a" if not np.isfinite(rate) else f"{rate:.0%} [{lo:.0%}, {hi:.0%}]"


def _how(g: "_Grid", food: str, action: str) -> str:
    """How one (action, food) cell went, from its rollouts: its rate, the failures by class, and the mechanisms
    behind them: pieces pierced, and phases a force/torque threshold ended (the approach's is its contact
    threshold; a grasp or extraction ended by one was cut short), e.g. "action 9 60%: 4 failed attempt; pierced
    6/10; approach ended on its threshold 10/10; grasp cut short 10/10 (a median 4% of its motion ran)"."""
    c = g.cov[(g.cov["food"] == food) & (g.cov["action"] == action)]
    if not len(c):
        return ""
    c = c.iloc[0]
    n = int(c["n"])
    label = f"action {g.ids[action]}" if action in g.ids else str(action)
    counts = {f: int(c["n_" + f.replace(" ", "_")]) for f in FAILURE_CLASSES}
    fails = ", ".join(f"{k} {f}" for f, k in counts.items() if k)
    cut = {ph: int(c["n_cut_" + ph]) for ph in ("approach", "grasp", "extraction")}
    ran = c["grasp_done_median"]
    parts = [fails, f"pierced {int(c['n_pierced'])}/{n}",
             f"approach ended on its threshold {cut['approach']}/{n}" if cut["approach"] else "",
             f"grasp cut short {cut['grasp']}/{n}" + (f" (a median {ran:.0%} of its motion ran)" if np.isfinite(ran)
                                                      else "") if cut["grasp"] else "",
             f"extraction cut short {cut['extraction']}/{n}" if cut["extraction"] else ""]
    return f"{label} {c['rate']:.0%}: " + "; ".join(x for x in parts if x)


def _food_how(g: "_Grid", food: str) -> str:
    """A failing food with how its best library action went: "grape (action 9 60%: ...)"."""
    return f"{food} ({_how(g, food, g.foods.loc[food, 'library_action'])})"


def _row(no, finding, paper, sim, test, ok, basis, why="") -> dict:
    return {"finding": no, "statement": finding, "paper": paper, "simulated": sim, "test": test,
            "reproduced": {True: "yes", False: "no"}.get(ok, "n/a"), "basis": basis, "why_not": "" if ok is True else why}


@dataclass
class _Grid:
    """The simulated grid as the findings read it: cov per action x food, foods per food, bk by k."""
    cov: pd.DataFrame
    foods: pd.DataFrame
    allrow: pd.DataFrame
    bk: pd.DataFrame
    ids: dict
    benchmark: float
    acceptable: float
    calibrated: bool = False   # the food models carry the optional outcome calibration (stages/calibrate.py)

    def on_baselines(self) -> str:
        """The basis of a finding's baseline part: an input when the food models were fitted to those outcomes."""
        return "baselines: calibrated on; library: prediction" if self.calibrated else "prediction"

    @property
    def lib(self) -> pd.DataFrame:
        return self.cov[self.cov["kind"] != "baseline"]

    @property
    def lr(self) -> pd.Series:
        return self.foods["library_rate"] if len(self.foods) else pd.Series(dtype=float)

    def rate(self, food, tag):
        f = self.foods
        return (f.loc[food, f"{tag}_rate"], f.loc[food, f"{tag}_low"], f.loc[food, f"{tag}_high"]) \
            if food in f.index else (np.nan, np.nan, np.nan)


def _coverage_13_of_14(g: _Grid) -> dict:
    lr = g.lr
    n90 = int((lr >= 0.9).sum())
    hardest = lr.index[lr == lr.min()].tolist() if len(lr) else []
    ok = bool(len(lr)) and n90 >= len(lr) - 1 and "spinach" in hardest
    return _row(1, "Best human-informed action >= 90% on 13 of 14 foods; spinach the hardest (70%)",
                "13 of 14; spinach 70%", f"{n90} of {len(lr)}; hardest {', '.join(hardest) or 'n/a'}; spinach "
                + _ci(*g.rate("spinach", "library")), "foods >= 90% >= n - 1, spinach among the lowest", ok,
                "prediction", "foods below 90%: " + "; ".join(
                    _food_how(g, f) for f in lr[lr < 0.9].index))


def _pooled_above_baselines(g: _Grid) -> dict:
    if len(g.allrow):
        a = g.allrow.iloc[0]
        ok = bool(a["library_low"] > a["baseline_high"])
        sim = (f"library {_ci(a['library_rate'], a['library_low'], a['library_high'])}, baseline "
               f"{_ci(a['baseline_rate'], a['baseline_low'], a['baseline_high'])}")
        why = "the intervals overlap" + ("" if a["library_low"] <= 0.946 <= a["library_high"] else
                                         "; 94.6% is outside the simulated interval")
    else:
        ok, sim, why = False, "n/a", "no rollouts"
    return _row(2, "Pooled best-per-food library 94.6%, interval above the best baseline's", "94.6% (n = 140)", sim,
                "library Wilson low > baseline Wilson high", ok, "prediction", why)


def _firm_pieces(g: _Grid) -> dict:
    parts, base_ok, lib_ok = [], True, True
    for f in FIRM:
        b, lb = g.rate(f, "baseline")[0], g.rate(f, "library")[0]
        parts.append(f"{f} {_pct(b)}/{_pct(lb)}")
        base_ok &= bool(np.isfinite(b) and b >= g.benchmark)
        lib_ok &= bool(np.isfinite(lb) and np.isfinite(b) and lb >= b)
    return _row(3, "Firm pieces: baselines >= 80%, library as good or slightly better",
                "baselines >= 80%; library >= baseline", "baseline/library: " + "; ".join(parts),
                f"every firm food: best baseline >= {g.benchmark:.0%} and best library >= best baseline",
                base_ok and lib_ok, g.on_baselines(),
                "; ".join(x for x in (
                    f"baseline below {g.benchmark:.0%}" if not base_ok else "",
                    "library below baseline: " + "; ".join(
                        _food_how(g, f) for f in FIRM
                        if f in g.foods.index and not g.rate(f, "library")[0] >= g.rate(f, "baseline")[0])
                    if not lib_ok else "") if x))


def _in_food_contact(g: _Grid) -> dict:
    parts, base_ok, lib_ok = [], True, True
    for f in CONTACT:
        (b, blo, bhi), lb = g.rate(f, "baseline"), g.rate(f, "library")[0]
        parts.append(f"{f} {_ci(b, blo, bhi)}/{_pct(lb)}")
        base_ok &= bool(np.isfinite(b) and blo <= 0.7 and bhi >= 0.6)
        lib_ok &= bool(np.isfinite(lb) and lb >= 0.9)
    return _row(4, "Sandwich, fries, noodles, rice: baselines 60-70%, library >= 90%",
                "baselines 60-70%; library >= 90%", "baseline/library: " + "; ".join(parts),
                "best baseline's Wilson interval meets 60-70%; best library >= 90%",
                base_ok and lib_ok, g.on_baselines(),
                "; ".join(x for x in (
                    "baseline interval misses 60-70%: " + ", ".join(
                        f for f in CONTACT if f in g.foods.index
                        and not (g.rate(f, "baseline")[1] <= 0.7 and g.rate(f, "baseline")[2] >= 0.6))
                    if not base_ok else "",
                    "library below 90%: " + "; ".join(
                        _food_how(g, f) for f in CONTACT
                        if f in g.foods.index and not g.rate(f, "library")[0] >= 0.9)
                    if not lib_ok else "") if x))


def _impossible_for_baselines(g: _Grid) -> dict:
    parts, ok = [], True
    for f in IMPOSSIBLE:
        b, blo, bhi = g.rate(f, "baseline")
        parts.append(f"{f} {_ci(b, blo, bhi)}")
        ok &= bool(np.isfinite(b) and b == 0)
    return _row(5, "Jello and spinach: baselines 0%", "0% (0/10 each)", "; ".join(parts), "best baseline 0 successes",
                ok, "calibrated on" if g.calibrated else "prediction", "a baseline acquires one of them")


def _good_actions(g: _Grid) -> dict:
    if not g.ids:
        return _row(6, "Ten of the 11 actions >= 70% on some food; action 9 on none", "10 of 11", "n/a", "needs the "
                    "paper's medoids", None, "prediction", "the library's medoids are not the paper's")
    lib, ids = g.lib, g.ids
    per = lib.assign(pid=lib["action"].map(ids)).dropna(subset=["pid"]).groupby("pid")["rate"].max()
    good = sorted(int(i) for i in per.index[per >= g.acceptable])
    others = [i for i in per.index.astype(int) if i != CUTTING]
    ok = CUTTING not in good and all(i in good for i in others)
    weak = ("below 70% everywhere: actions " + ", ".join(str(i) for i in others if i not in good)
            if any(i not in good for i in others) else "")
    cutting = ("action 9 reaches 70% on " + ", ".join(sorted(lib.loc[(lib["action"].map(ids) == CUTTING)
                                                                     & (lib["rate"] >= g.acceptable), "food"]))
               if CUTTING in good else "")
    return _row(6, "Ten of the 11 actions >= 70% on some food; action 9 (cutting) on none",
                "10 of 11; not action 9", f"{len(good)} of {len(per)}: actions {good}; action 9 best "
                + _pct(per.get(CUTTING, np.nan)), "every paper action but 9 >= 70% on some food, 9 on none", ok,
                "prediction", "; ".join(x for x in (weak, cutting) if x))


def _coverage_by_k(g: _Grid) -> dict | None:
    if not len(g.bk):
        return None
    b = g.bk.set_index("k")
    kmax = int(b.index.max())
    full = set(g.lr.index[g.lr >= g.benchmark]) if len(g.lr) else set()
    kept = [int(k) for k in b.index if k >= 8]
    lost = {int(k): set(str(b.loc[k, "foods_below_benchmark"]).split(",")) - {""} for k in b.index}
    held = all(not (full & lost[k]) for k in kept)
    jello_below = [k for k in b.index if k < 8 and "jello" in lost[int(k)] and "jello" in full]
    ok = held and bool(jello_below) and max(jello_below) == 7
    return _row(7, "Coverage holds for k >= 8, lost below when jello's only action goes",
                "holds k >= 8; lost at k = 7 (jello)",
                f"k = {kmax}: {len(full)} foods >= {g.benchmark:.0%}; lost at k >= 8: "
                + (", ".join(f"k={k}: {','.join(sorted(full & lost[k]))}" for k in kept if full & lost[k]) or "none")
                + "; jello lost at k = " + (", ".join(map(str, sorted(jello_below))) or "never"),
                "foods covered at full k stay covered for k >= 8; jello lost from k = 7 (" + str(b["k_rule"].iloc[0])
                + ")", ok, "prediction", "coverage changes at another k than the paper's" + _jello_drop(g.cov, g.bk))


def _scooped_mass(g: _Grid) -> dict:
    parts, ok = [], True
    for f in ("rice", "mashed_potatoes"):
        sub = g.cov[g.cov["food"] == f]
        ta = sub.loc[sub["action"] == "TA", "mean_mass_g"]
        lm = sub.loc[sub["kind"] != "baseline", "mean_mass_g"]
        if len(ta) and len(lm):
            parts.append(f"{f}: library {1000 * lm.mean():.0f} mg vs TA {1000 * ta.iloc[0]:.0f} mg")
            ok &= bool(lm.mean() > ta.iloc[0])
        else:
            ok = False
    return _row(8, "Library acquires more rice and potato mass than TA", "rice 258 mg vs 212 mg (potato given as 890 "
                "vs 5930 mg, the text says greater)", "; ".join(parts) or "n/a",
                "mean mass per trial over the library's actions > TA's", ok, "prediction", "TA acquires as much or more")


def _optimal_actions(g: _Grid) -> dict:
    if not g.ids:
        return _row(9, "The paper's optimal actions per food", "7 of 7", "n/a", "needs the paper's medoids", None,
                    "prediction", "the library's medoids are not the paper's")
    inv = {v: k for k, v in g.ids.items()}
    hits, parts, missed = 0, [], []
    for f, pid in OPTIMAL.items():
        sub = g.lib[g.lib["food"] == f]
        a = inv.get(pid)
        if not len(sub) or a is None:
            continue
        best = sub["rate"].max()
        r_a = float(sub.loc[sub["action"] == a, "rate"].max())
        hit = bool(r_a >= best and best > 0)   # a tie at 0% (nothing acquires it) is no hit
        hits += hit
        parts.append(f"{f} {pid}: {r_a:.0%}{'' if hit else f' (best {best:.0%})'}")
        if not hit:
            missed.append(f"{f} ({_how(g, f, a)})")
    return _row(9, "Optimal actions: 0 spinach, 1 carrot, 2 banana, 3 strawberry, 6 potato, 8 jello, 10 sandwich",
                "7 of 7", f"{hits} of {len(OPTIMAL)} at their food's best rate: " + "; ".join(parts),
                "the paper's optimal action at its food's best library rate (ties count, not at 0%), all 7",
                hits == len(OPTIMAL), "prediction",
                f"{len(OPTIMAL) - hits} of 7 are not the best: " + "; ".join(missed))


FINDINGS = [_coverage_13_of_14, _pooled_above_baselines, _firm_pieces, _in_food_contact, _impossible_for_baselines,
            _good_actions, _coverage_by_k, _scooped_mass, _optimal_actions]


def findings(cov: pd.DataFrame, cf: pd.DataFrame, bk: pd.DataFrame, ids: dict, benchmark: float, acceptable: float,
             calibrated: bool = False) -> pd.DataFrame:
    """The nine findings of Sec. 5.2 against the simulated grid (cov: per action x food; cf: per food; bk: by k).
    calibrated: the food models were fitted to the baselines' outcomes (then those parts are inputs, not
    predictions)."""
    g = _Grid(cov, cf[cf["food"] != "(all)"].set_index("food"), cf[cf["food"] == "(all)"], bk, ids, benchmark,
              acceptable, calibrated)
    return pd.DataFrame([r for r in (f(g) for f in FINDINGS) if r is not None])
