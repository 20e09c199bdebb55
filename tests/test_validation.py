"""Validation stages: food_models -> rollouts -> coverage -> report_validation, and the coverage math."""
from __future__ import annotations


import numpy as np
import pandas as pd
import pytest

from conftest import run_stage
from stages import coverage, food_models, report_validation, rollout_frames, rollouts
from stages.common import criteria
from pipeline.stage import StageError
from stages.common.sim import executor, foods



def _params(module, **kw) -> dict:
    """A stage's complete params (its defaults and the shared values it reads, e.g. sim_hold_time), kw on top."""
    from pipeline.stage import Stage
    return Stage.from_module(module.__name__).full_params(kw)


def _rollouts(actions, fm, params, plan=None, each=True) -> dict:
    """The rollouts stage as the runner feeds it: its plan from the rollout_plan stage (every action on every food),
    run once per plan key (each=False: one call on the whole plan)."""
    from stages import rollout_plan
    if plan is None:
        plan = run_stage(rollout_plan, {"actions": actions, "food_models": fm}, {})["rollout_plan"]
    return run_stage(rollouts, {"rollout_plan": plan, "actions": actions, "food_models": fm}, params, each=each)


@pytest.fixture(scope="module")
def acts(paper_actions):
    return paper_actions


def test_wilson_against_known_values():
    lo, hi = criteria.wilson([8, 0, 10], [10, 10, 10])
    # 8/10: the standard Wilson 95% score interval is [0.4902, 0.9433]
    assert lo[0] == pytest.approx(0.4902, abs=1e-4) and hi[0] == pytest.approx(0.9433, abs=1e-4)
    assert lo[1] == 0.0 and hi[1] == pytest.approx(0.2775, abs=1e-4)
    assert hi[2] == pytest.approx(1.0) and lo[2] == pytest.approx(0.7225, abs=1e-4)


def test_actions_fixture_follows_the_contract(acts):
    assert list(acts["action"][:4]) == ["VS", "TV", "TA", "A0"] and len(acts) == 14
    assert acts["cluster_size"].iloc[3:].sum() == 407
    cols = ["Pre_Grasp_Initial_Utensil_Transform_Translation_" + a for a in "XYZ"]
    vs = acts.iloc[0]
    assert np.linalg.norm(vs[cols].to_numpy(float)) == pytest.approx(1.0)  # the robot file's direction [0, 0, 1]
    start = executor.effective_action(vs.to_dict(), "robot")
    assert np.linalg.norm([start[c] for c in cols]) == pytest.approx(executor.SimParams().start_distance)


def _fake_rollouts(rates: dict, n: int = 10) -> pd.DataFrame:
    rows = []
    for (a, f), r in rates.items():
        k = int(round(r * n))
        for t in range(n):
            ok = t < k
            # successes pierced the piece; every grasp of a medoid is cut short, after 20% of its motion
            rows.append({"action": a, "food": f, "trial": t, "success": ok, "mass_acquired_g": 1.0 * ok,
                         "failure": "" if ok else "failed attempt", "pierced": int(ok), "cut_approach": True,
                         "cut_grasp": a != "VS", "cut_extraction": False,
                         "grasp_done": np.nan if a == "VS" else 0.2})
    return pd.DataFrame(rows)


def test_coverage_tables(acts):
    rates = {("VS", "jello"): 0.0, ("A8", "jello"): 0.9, ("A0", "jello"): 0.5,
             ("VS", "carrot"): 0.8, ("A8", "carrot"): 0.7, ("A0", "carrot"): 1.0}
    sub = acts[acts["action"].isin(["VS", "A0", "A8"])].reset_index(drop=True)
    out = run_stage(coverage, {"rollouts": _fake_rollouts(rates), "actions": sub}, _params(coverage))
    cov = out["coverage"].set_index(["action", "food"])
    assert cov.loc[("A8", "jello"), "successes"] == 9
    assert cov.loc[("A8", "jello"), "wilson_low"] == pytest.approx(criteria.wilson([9], [10])[0][0])
    # how the rollouts went, for the findings' "why not"
    assert cov.loc[("A8", "jello"), "n_pierced"] == 9 and cov.loc[("A8", "jello"), "n_cut_grasp"] == 10
    assert cov.loc[("VS", "jello"), "n_cut_grasp"] == 0 and np.isnan(cov.loc[("VS", "jello"), "grasp_done_median"])
    assert cov.loc[("A0", "carrot"), "grasp_done_median"] == pytest.approx(0.2)
    cf = out["coverage_foods"].set_index("food")
    assert cf.loc["jello", "library_action"] == "A8" and cf.loc["jello", "baseline_rate"] == 0.0
    assert cf.loc["carrot", "best_action"] == "A0" and cf.loc["carrot", "baseline_action"] == "VS"
    assert cf.loc["(all)", "library_successes"] == 19 and cf.loc["(all)", "library_n"] == 20
    ca = out["coverage_actions"].set_index("action")
    assert ca.loc["A8", "reaches_benchmark"] and ca.loc["A8", "best_library_action_for"] == "jello"
    assert not ca.loc["VS", "reaches_acceptable"] or ca.loc["VS", "best_rate"] >= 0.7
    # A0's cluster (45 points) is larger than A8's (27): keeping one medoid keeps A0 and loses jello
    bk = out["coverage_by_k"]
    assert bk["k_rule"].iloc[0] == "largest clusters kept"
    params = _params(coverage, k_min=1)
    bk = run_stage(coverage, {"rollouts": _fake_rollouts(rates), "actions": sub}, params)["coverage_by_k"]
    bk = bk.set_index("k")
    assert bk.loc[2, "coverage"] and not bk.loc[1, "coverage"] and bk.loc[1, "foods_below_benchmark"] == "jello"



def test_a_finding_not_reproduced_says_how_the_rollouts_went(acts):
    """The findings' "why not" names, for each food that fails, its best library action's failures and the
    mechanisms behind them (pierced, the thresholds that ended a phase, how much of the grasp ran); a paper medoid
    by its action number (A0 is the paper's action 2)."""
    sub = acts[acts["action"].isin(["VS", "A0"])].reset_index(drop=True)
    out = run_stage(coverage, {"rollouts": _fake_rollouts({("VS", "grape"): 1.0, ("A0", "grape"): 0.6}),
                               "actions": sub}, _params(coverage))
    why = out["validation_findings"].set_index("finding").loc[1, "why_not"]
    assert why == ("foods below 90%: grape (action 2 60%: 4 failed attempt; pierced 6/10; approach ended on its threshold "
                   "10/10; grasp cut short 10/10 (a median 20% of its motion ran))")

def test_food_models_table_and_bad_entry():
    params = food_models.STAGE["params"]
    fm = run_stage(food_models, {}, params)["food_models"]
    assert len(fm) == 14 and set(fm["form"]) == {"piece", "layers", "particles"}
    only = run_stage(food_models, {}, {"only_foods": ["kiwi", "grape"]})["food_models"]
    assert sorted(only["food"]) == ["grape", "kiwi"]
    with pytest.raises(StageError, match="only_foods names mango, not in foods.toml"):
        run_stage(food_models, {}, {"only_foods": ["kiwi", "mango"]})
    out = food_models.food_table({**foods.load_foods(), "mystery": {"form": "piece", "shape": "box"}})
    assert "mystery" not in set(out["food_models"]["food"])
    assert out["exclusions"]["key"].tolist() == ["mystery"]


def test_small_grid_end_to_end(acts):
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    fm = fm[fm["food"].isin(["carrot", "banana"])].reset_index(drop=True)
    sub = acts[acts["action"].isin(["VS", "A1"])].reset_index(drop=True)
    params = _params(rollouts, sim_trials=2, sim_hold_time=1.0)
    ro = _rollouts(sub, fm, params, each=False)["rollouts"]   # one call on both foods
    assert len(ro) == 2 * 2 * 2 and list(ro.columns) == rollouts.COLUMNS
    assert set(ro.loc[~ro["success"], "failure"]) <= set(coverage.FAILURES)
    assert (ro.loc[ro["success"], "failure"] == "").all()
    # one task per food gives the same rows as one task for both (worker-count independence)
    per_food = pd.concat([_rollouts(sub, fm.iloc[[i]], params)["rollouts"]
                          for i in range(len(fm))], ignore_index=True)
    pd.testing.assert_frame_equal(per_food.sort_values(["food", "action", "trial"]).reset_index(drop=True),
                                  ro.sort_values(["food", "action", "trial"]).reset_index(drop=True))
    cov = run_stage(coverage, {"rollouts": ro, "actions": sub}, _params(coverage))
    assert cov["coverage"]["n"].eq(2).all()
    shown = run_stage(rollout_frames, {**cov, "rollouts": ro, "actions": sub, "food_models": fm},
                      _params(rollout_frames, sim_hold_time=1.0))["rollout_frames"]
    # one rollout a food: its best library action's trial 0, re-simulated to the outcome the rollouts stage counted
    assert sorted(shown["food"]) == ["banana", "carrot"]
    counted = ro.set_index(["food", "action", "trial"])["success"]
    assert all(counted[(f["food"], f["action"], f["trial"])] == f["success"] for f in shown.to_dict("records"))
    rep = run_stage(report_validation, {**cov, "rollouts": ro, "actions": sub, "food_models": fm,
                                        "rollout_frames": shown}, _params(report_validation, sim_hold_time=1.0))
    page = rep["files"]["reports/validation.html"]
    assert page.startswith(b"<!doctype html>") and page.count(b"data:image/png") >= 4
    assert page.count(b"<b>banana</b>, action") == 1
    # the in-food paragraph: how far the library's grasp moves the fork down, and the plate the fork meets
    a1 = sub.set_index("action").loc["A1"]
    down = -1000.0 * float(a1["Grasp_In_Food_Twist_Linear_Z"]) * float(a1["Grasp_Duration"])
    assert f"command the fork a median {down:.0f} mm down".encode() in page, down
    assert b"The arm yields with sim_arm_stiffness = 2000 N/m" in page   # the fitted compliance, in series


def test_bad_action_row_is_excluded(acts):
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    fm = fm[fm["food"] == "kiwi"]
    sub = acts[acts["action"].isin(["TA"])].copy()
    bad = sub.copy()
    bad["action"] = "BAD"
    bad["Grasp_Duration"] = np.nan
    from stages import rollout_plan
    both = pd.concat([sub, bad])
    plan = run_stage(rollout_plan, {"actions": both, "food_models": fm}, {})
    out = _rollouts(both, fm, _params(rollouts, sim_trials=1, sim_hold_time=0.5), plan["rollout_plan"])
    assert set(out["rollouts"]["action"]) == {"TA"} and "exclusions" not in out   # the plan excluded it, once
    assert plan["exclusions"]["key"].tolist() == ["BAD"] and plan["exclusions"]["key_kind"].tolist() == ["action"]


def test_a_food_value_of_the_wrong_kind_is_an_exclusion():
    models = foods.load_foods()
    models["kiwi"] = {**models["kiwi"], "parts": "two"}
    out = food_models.food_table(models)
    assert "kiwi" not in set(out["food_models"]["food"]) and len(out["food_models"]) == len(models) - 1
    assert list(out["exclusions"]["key"]) == ["kiwi"] and "ValueError" in out["exclusions"]["reason"].iloc[0]


def test_paper_cluster_ids_for_the_papers_medoids(acts):
    from stages.common.sim import paper
    ids = paper.paper_ids(acts)
    assert sorted(ids.values()) == list(range(11)) and not {"VS", "TV", "TA"} & set(ids)
    # the pipeline's A-numbers are its own; the paper's cutting action 9 and jello action 8 are found by value
    assert ids["A2"] == 9 and ids["A6"] == 8 and ids["A9"] == 0


def test_best_foods_lists_every_food_at_the_best_rate_and_findings_have_nine_rows(acts):
    rates = {("A0", "banana"): 1.0, ("A0", "carrot"): 1.0, ("A0", "jello"): 0.2, ("VS", "banana"): 0.9,
             ("VS", "carrot"): 0.8, ("VS", "jello"): 0.0}
    sub = acts[acts["action"].isin(["VS", "A0"])].reset_index(drop=True)
    out = run_stage(coverage, {"rollouts": _fake_rollouts(rates), "actions": sub}, _params(coverage))
    ca = out["coverage_actions"].set_index("action")
    assert ca.loc["A0", "best_foods"] == "banana,carrot" and ca.loc["A0", "paper_action"] == 2
    assert ca.loc["A0", "n_foods_benchmark"] == 2 and ca.loc["VS", "n_foods_acceptable"] == 2
    f = out["validation_findings"].set_index("finding")
    assert list(f.index) == list(range(1, 10)) and set(f["reproduced"]) <= {"yes", "no", "n/a"}
    assert f.loc[5, "reproduced"] == "no"                    # only jello observed, and VS is 0 there: spinach missing
    # no outcome is an input by default: every finding is a prediction
    assert f.loc[5, "basis"] == "prediction" and f.loc[2, "basis"] == "prediction"


def test_contact_trace_layout(acts):
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    fm = fm[fm["food"] == "kiwi"].reset_index(drop=True)
    sub = acts[acts["action"].isin(["VS"])].reset_index(drop=True)
    ro = _rollouts(sub, fm, _params(rollouts, sim_trials=1))["rollouts"]
    tr = np.asarray(ro["contact_trace"].iloc[0], dtype=float)
    assert tr.size and tr.size % len(rollouts.TRACE_FIELDS) == 0
    tr = tr.reshape(-1, len(rollouts.TRACE_FIELDS))
    dt = executor.SimParams().time_step
    assert tr[0, 0] == 0 and np.allclose(np.diff(tr[:, 0]), dt) and tr[-1, 0] <= 0.3 + 1e-9
    # pressing the tines into the kiwi: the force along the tines (+Z of the fork) rises from first touch until it
    # breaks in (1.5 N over four tines), the other components stay small
    assert tr[:, 3].max() > max(0.3, tr[0, 3]) and np.abs(tr[:, 1:3]).max() < tr[:, 3].max()


def test_speed_work_leaves_outcomes_alone(acts):
    """The hold ends once the scene is at rest and the free-space part of the approach is skipped: the same
    outcomes and masses as the full simulation, on these rollouts."""
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    fm = fm[fm["food"].isin(["banana", "kiwi", "jello"])].reset_index(drop=True)
    sub = acts[acts["action"].isin(["VS", "TA", "A6"])].reset_index(drop=True)
    base = _params(rollouts, sim_trials=2)
    fast = _rollouts(sub, fm, base)["rollouts"]
    full = _rollouts(sub, fm, {**base, "sim_rest_stop": False, "sim_approach_skip": False})["rollouts"]
    assert fast["success"].tolist() == full["success"].tolist()
    assert fast["failure"].tolist() == full["failure"].tolist()
    assert np.allclose(fast["mass_acquired_g"], full["mass_acquired_g"], atol=1e-6)
    assert fast["sim_duration"].sum() < 0.8 * full["sim_duration"].sum()


def test_rollouts_split_by_plan_key_equal_one_call(acts):
    from stages import rollout_plan
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    fm = fm[fm["food"].isin(["kiwi", "banana"])].reset_index(drop=True)
    sub = acts[acts["action"].isin(["TV", "A3"])].reset_index(drop=True)
    plan = run_stage(rollout_plan, {"actions": sub, "food_models": fm}, {})["rollout_plan"]
    assert plan["plan_key"].tolist() == ["banana/000", "banana/001", "kiwi/000", "kiwi/001"]
    params = _params(rollouts, sim_trials=1, sim_hold_time=1.0)
    whole = _rollouts(sub, fm, params, each=False)["rollouts"]
    parts = pd.concat([_rollouts(sub, fm, params, plan.iloc[[i]])["rollouts"] for i in range(len(plan))],
                      ignore_index=True)
    pd.testing.assert_frame_equal(whole, parts)


def test_findings_table_html_is_deterministic():
    """The report's findings table is the same bytes every time (pandas' Styler draws a random id unless told)."""
    from stages import report_validation
    fnd = pd.DataFrame([{"finding": 1, "statement": "s", "paper": "p", "simulated": "x", "test": "t",
                         "reproduced": "yes", "basis": "prediction", "why_not": ""}])
    assert report_validation._findings(fnd) == report_validation._findings(fnd.copy())


def test_simulator_settings_are_declared_once_and_reach_every_sim_stage(acts):
    """One SimParams declaration: every stage that simulates reads the same shared sim_* / robot_* values, none keeps
    its own copy, and the robot profile the library exports with is the one the simulator applies."""
    from dataclasses import fields

    from pipeline.stage import Stage
    from stages import online_pool, template_rollouts
    from stages.common.sim import settings
    names = {f.name for f in fields(executor.SimParams)}
    for module in (rollouts, template_rollouts, online_pool, report_validation, rollout_frames):
        st = Stage.from_module(module.__name__)
        assert set(settings.SIM_SHARED) <= set(st.shared), module.__name__
        assert not names & set(st.params) and "seed" not in st.params, module.__name__
    lib = Stage.from_module("stages.library")
    assert {"robot_torque", "robot_ext_force", "robot_grasp_torque", "robot_min_rotation_deg"} <= set(lib.shared)
    # a shared robot value changes what the simulator executes
    row = acts[acts["kind"] == "medoid"].iloc[0].to_dict()
    prm = executor.params_from(_params(rollouts, robot_torque=3.0, sim_hold_time=2.0))
    assert prm.hold_time == 2.0 and prm.robot_torque == 3.0
    a = executor.effective_action(row, "robot", robot=prm)
    assert a["Pre_Grasp_Torque_Threshold"] == 3.0 and a["Extraction_Torque_Threshold"] == 3.0
    assert executor.effective_action(row, "robot")["Pre_Grasp_Torque_Threshold"] == 4.0


def test_sim_settings_load_no_pybullet():
    import subprocess
    import sys
    code = ("import sys, stages; from stages.common.sim import settings; "
            "assert 'pybullet' not in sys.modules, 'pybullet imported'; print(len(stages.SHARED))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_the_report_says_what_the_simulation_does_not_reproduce(acts):
    """The limits section is read from the food models and the actions: a round piece's friction angle on the plate
    against the library's approach angles, a continuous food whose one cluster already makes a success, the
    leaf's wedge and pierce rules, the pierce cone and the cut as the run's parameters set them, and the grip as the run sets it."""
    from stages.common import schema
    fm = run_stage(food_models, {}, food_models.STAGE["params"])["food_models"]
    page = report_validation._limits(fm, acts, _params(report_validation))
    lib = acts[acts["kind"] != "baseline"]
    xyz = lib[schema.INITIAL_TRANSLATION].to_numpy(float)
    off = np.degrees(np.arctan2(np.hypot(xyz[:, 0], xyz[:, 1]), xyz[:, 2]))
    grape_angle = np.degrees(np.arctan(0.5))   # the grape-plate pair's friction, 0.5, as Bullet now applies it
    assert "grape: a round piece pushed through its plate contact slides once the push is more than 27 degrees" in page
    assert f"{int((off > grape_angle).sum())} of the {len(lib)} library actions start at a steeper" in page
    assert "mashed_potatoes: one cluster (240 mg) already reaches the 200 mg" in page
    assert "rice: one cluster" not in page and "noodles: one cluster" not in page   # 40 mg clusters; a real noodle
    assert "spinach: the leaf is caught" in page
    assert "within 60 degrees of its axis (sim_pierce_cone" in page and "(sim_cut_slots)" in page
    assert "rows (world x, y, z and three turns) at that one limit" in page and "slips along the tines only" in page
    assert page.count("<li>") == 8   # donut, grape, potato, spinach, the cone, the cut, the grip, the rest
    off_page = report_validation._limits(fm, acts, _params(report_validation) | {"sim_cut_slots": False,
                                                                               "sim_pierce_rule": "pressure"})
    assert "sim_cut_slots" not in off_page and "sim_pierce_cone" not in off_page
    old_grip = report_validation._limits(fm, acts, _params(report_validation) | {"sim_grip_coulomb": False})
    assert "a slip lets it move every way" in old_grip and "slips along the tines only" not in old_grip
