"""Calibration of food parameters to observed robot outcomes (stages/calibrate.py)."""
from __future__ import annotations

import json

import pandas as pd
import pytest

from conftest import run_stage
from stages import calibrate, food_models
from stages.common.sim import foods


def test_shipped_observed_table_is_the_papers_baselines_only():
    obs = calibrate.read_observed()
    assert set(obs["actions"]) == {"VS|TV|TA"} and (obs["aggregate"] == "best").all()
    rng = obs.set_index("food")[["success_low", "success_high"]]
    assert rng.loc["jello"].tolist() == [0.0, 0.0] and rng.loc["spinach"].tolist() == [0.0, 0.0]
    assert rng.loc["rice"].tolist() == [0.6, 0.7] and rng.loc["carrot"].tolist() == [0.8, 1.0]
    assert len(obs) == 11 and obs["source"].str.contains("Sec. 5.2").all()


def test_bad_observed_table_is_a_clear_error(tmp_path):
    p = tmp_path / "obs.csv"
    p.write_text("food,actions,n,success_low\ncarrot,VS,10,0.8\n")
    with pytest.raises(ValueError, match="lacks column"):
        calibrate.read_observed(p)
    p.write_text("food,actions,aggregate,n,success_low,success_high,source\ncarrot,VS,best,10,0.9,0.5,me\n")
    with pytest.raises(ValueError, match="success_low <= success_high"):
        calibrate.read_observed(p)


def test_residual_and_factors():
    assert calibrate.residual(0.65, 0.6, 0.7) == 0 and calibrate.residual(0.3, 0.6, 0.7) == pytest.approx(0.3)
    assert calibrate.residual(1.0, 0.0, 0.0) == 1.0
    m = foods.load_foods()
    s = foods.apply_factors(m["sandwich"], 2.0, 0.5)
    assert [x["hold_per_cm"] for x in s["layers"]] == [2 * x["hold_per_cm"] for x in m["sandwich"]["layers"]]
    assert [x["pierce_force"] for x in s["layers"]] == [0.5 * x["pierce_force"] for x in m["sandwich"]["layers"]]
    sp = foods.apply_factors(m["spinach"], 1.0, 2.0)
    assert sp["wedge_force"] == 2 * m["spinach"]["wedge_force"] and m["spinach"]["wedge_force"] == 0.12
    # sizes, masses, friction are measured quantities: never touched
    assert s["size"] == m["sandwich"]["size"] and sp["friction"] == m["spinach"]["friction"]


def _calibration_table(**factors):
    """A calibration artifact as the calibrate stage writes it: {food: (hold, pierce)}."""
    return pd.DataFrame([{"food": f, "hold": h, "pierce": p, "actions": "VS", "aggregate": "best", "n": 10,
                          "observed_low": 0.0, "observed_high": 0.0, "residual_fitted": 0.0}
                         for f, (h, p) in factors.items()])


def test_outcome_calibration_is_an_option_never_the_default():
    """The food models are physics by default (issue 29): no outcome factor is applied unless
    food_models.outcome_calibration is set, and then exactly the calibration artifact's factors."""
    cal = {"calibration": _calibration_table(jello=(0.5, 2.0))}
    fm = run_stage(food_models, cal, food_models.STAGE["params"])["food_models"]
    assert not any("calibration" in json.loads(j) for j in fm["params_json"])
    none = run_stage(food_models, {}, {"outcome_calibration": True})["food_models"]   # never calibrated: hand-set
    pd.testing.assert_frame_equal(none, fm)
    on = run_stage(food_models, cal, food_models.STAGE["params"] | {"outcome_calibration": True})["food_models"]
    jello = json.loads(on.set_index("food").loc["jello", "params_json"])
    hand = foods.load_foods()["jello"]
    assert jello["calibration"]["hold"] == 0.5
    assert jello["hold_per_cm"] == pytest.approx(0.5 * hand["hold_per_cm"])
    assert jello["pierce_force"] == pytest.approx(2.0 * hand["pierce_force"])
    others = on[on["food"] != "jello"]["params_json"]
    assert not any("calibration" in json.loads(j) for j in others)


def test_fit_moves_a_food_into_the_observed_range_reproducibly(paper_actions):
    """Jello, whose grip (from a gel's modulus and wet friction) lets it slide off VS's pull, observed always to
    come up: the fit strengthens the grip, and the same inputs and seed give the same parameters."""
    acts = paper_actions[paper_actions["action"] == "VS"].reset_index(drop=True)
    obs = pd.DataFrame([{"food": "jello", "actions": "VS", "aggregate": "best", "n": 2, "success_low": 1.0,
                         "success_high": 1.0, "source": "test"}])
    tables = {"actions": acts, "observed_outcomes": obs}
    a = run_stage(calibrate, tables, {"grid": 3, "sim_hold_time": 1.0})["calibration"]
    b = run_stage(calibrate, tables, {"grid": 3, "sim_hold_time": 1.0}, each=True)["calibration"]
    r = a.iloc[0]
    assert r["rate_prior"] < 1.0 and r["residual_fitted"] == 0.0 and r["rate_fitted"] == 1.0
    assert r["hold"] > 1.0 or r["pierce"] < 1.0
    assert r["evaluations"] >= 2 and json.loads(r["grid_json"])   # the residual at every point tried is kept
    pd.testing.assert_frame_equal(a, b)   # the whole artifact, byte for byte the same table


def test_calibrate_is_an_on_demand_stage_of_the_runner(tmp_path):
    """`acqlib run` leaves calibrate out; asked for by name it fits the observed table given with --observed
    (a source dataset, checked when read), one task per observed food, and writes the calibration artifact under the
    data root. food_models reads it when it exists (the lock sees it: food_models goes stale) and applies it only
    when asked."""
    from pipeline import catalog
    from pipeline.runner import RunConfig, Runner
    from stages import reference
    obs = tmp_path / "observed.csv"
    obs.write_text("# my robot's trials\nfood,actions,aggregate,n,success_low,success_high,source\n"
                   "kiwi,VS,best,1,1.0,1.0,test\nmystery,VS,best,1,0.0,0.0,test\n")
    cfg = dict(data=tmp_path / "data", raw=tmp_path / "no-raw", reports=tmp_path / "r", manifests=tmp_path / "m",
               workers=1, schema_csv=reference.path("action_schema_data.csv"), observed_outcomes=obs,
               overrides={"calibrate": {"grid": 2}, "shared": {"sim_hold_time": 0.5}})
    runner = Runner(RunConfig(**cfg), log=lambda *a: None)
    assert "calibrate" not in [s.name for s in runner.plan(None)]
    assert "calibrate" not in [s.name for s in runner.plan(["food_models"])]   # never built for food_models
    runner.run(["food_models"])
    before = catalog.load("food_models", cfg["data"])
    m = runner.run(["calibrate"])
    assert "calibrate" in m["executed"]
    cal = catalog.load("calibration", cfg["data"])
    assert cal["food"].tolist() == ["kiwi"] and cal["residual_fitted"].iloc[0] == 0.0
    ex = catalog.load("exclusions", cfg["data"])
    mine = ex[ex["stage"] == "calibrate"]
    assert "mystery" in set(mine["key"]) and set(mine["key_kind"]) == {"food"}   # a food, not a trial
    status = dict(Runner(RunConfig(**cfg), log=lambda *a: None).status(["food_models"]))
    assert status["food_models"] == ["input calibration changed"]
    Runner(RunConfig(**cfg), log=lambda *a: None).run(["food_models"])
    pd.testing.assert_frame_equal(catalog.load("food_models", cfg["data"]), before)   # physics only by default
    on = {**cfg, "overrides": {**cfg["overrides"], "food_models": {"outcome_calibration": True}}}
    Runner(RunConfig(**on), log=lambda *a: None).run(["food_models"])
    kiwi = json.loads(catalog.load("food_models", cfg["data"]).set_index("food").loc["kiwi", "params_json"])
    assert kiwi["calibration"]["hold"] == cal["hold"].iloc[0]
    bad = tmp_path / "bad.csv"
    bad.write_text("food,actions\nkiwi,VS\n")
    with pytest.raises(Exception, match="lacks column"):
        Runner(RunConfig(**{**cfg, "observed_outcomes": bad}), log=lambda *a: None).run(["calibrate"])
