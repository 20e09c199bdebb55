"""Online action selection (Experiment 2) and SCONE's templates: the policies on synthetic linear bandits whose answer
is known, the feature math, the template library, and a small run through the runner."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from conftest import run_stage
from pipeline import invoke
from pipeline.stage import Stage
from stages.common import contexts


# ---------------------------------------------------------------- synthetic linear bandits

def _bandit(policy, T, seed=0, lam=1000.0, alpha=0.01, scale=100.0, K=5, d=4, discrete=None, posthoc=False):
    """Bernoulli losses with expected loss theta_a . x (x0 = 1). Returns cumulative regret and best-arm flags."""
    rng = np.random.default_rng(123)
    theta = rng.uniform(0.1, 0.9, (K, d)) / d
    env, prng = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    ctx = None
    if discrete:   # foods: one-hot contexts, each with one clearly best arm (loss 0.1 against 0.6)
        d = discrete
        ctx = np.eye(d)
        theta = np.full((K, d), 0.6)
        theta[np.arange(d) % K, np.arange(d)] = 0.1
    m = contexts.LinearModel(K, d, d if posthoc else 0, lam, 1.0, use_posthoc=posthoc)
    regret, best = np.zeros(T), np.zeros(T, bool)
    for t in range(T):
        x = ctx[env.integers(discrete)] if ctx is not None else np.concatenate([[1.0], env.uniform(0, 1, d - 1)])
        el = theta @ x
        j, prob = contexts.choose(policy, m, scale * x, prng, alpha, 0.1)
        loss = float(env.random() < el[j])
        # post hoc context: a noisy copy of the context (informative about the loss, seen after acting)
        m.update(j, scale * x, loss, scale * (x + 0.05 * env.standard_normal(d)) if posthoc else None, prob)
        regret[t], best[t] = el[j] - el.min(), j == int(np.argmin(el))
    return np.cumsum(regret), best


@pytest.mark.parametrize("kw", [{}, {"lam": 1.0, "alpha": 1.0, "scale": 1.0}])
def test_linucb_regret_grows_sublinearly(kw):
    R, _ = _bandit("linucb", 4000, **kw)
    Rr, _ = _bandit("random", 4000, **kw)
    # linear growth would give R(4000) / R(1000) = 4; sqrt(T) growth gives 2
    assert R[-1] / R[999] < 2.6
    assert 3.5 < Rr[-1] / Rr[999] < 4.5
    assert R[-1] < 0.25 * Rr[-1]


@pytest.mark.parametrize("policy", ["linucb", "linucb_posthoc", "epsilon_greedy"])
def test_policies_find_the_best_arm_per_context(policy):
    # a few discrete contexts, like foods: the best arm of each must be found
    _, best = _bandit(policy.replace("_posthoc", ""), 3000, discrete=6, posthoc=policy.endswith("posthoc"))
    _, best_random = _bandit("random", 3000, discrete=6)
    floor = 0.85 if policy == "epsilon_greedy" else 0.95   # epsilon = 0.1 keeps exploring
    assert best[-500:].mean() > floor
    assert best_random[-500:].mean() < 0.4


def test_ridge_model_matches_lstsq_and_posthoc_uses_every_arm():
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(40, 3)), rng.normal(size=40)
    m = contexts.LinearModel(2, 3, 0, lam=2.0)
    for x, l in zip(X, y):
        m.update(1, x, l)
    ref = np.linalg.solve(X.T @ X + 2.0 * np.eye(3), X.T @ y)
    assert np.allclose(m.theta[1], ref) and np.allclose(m.theta[0], 0)
    assert np.allclose(m.cov[1], np.linalg.inv(X.T @ X + 2.0 * np.eye(3)))
    mp = contexts.LinearModel(2, 3, 2, lam=2.0, lam_posthoc=1.0, use_posthoc=True)
    for x, l in zip(X, y):
        mp.update(1, x, l, rng.normal(size=2))
    assert not np.allclose(mp.theta[1], m.theta[1])   # the post hoc data changed the solution


def test_argmin_random_breaks_ties_at_random():
    rng = np.random.default_rng(0)
    picks = {contexts.argmin_random(np.zeros(4), rng) for _ in range(50)}
    assert picks == {0, 1, 2, 3}
    assert contexts.argmin_random(np.array([1.0, 0.5, 2.0]), rng) == 1


# ---------------------------------------------------------------- features and intervals

def test_haptic_features_cut_at_the_z_threshold():
    t = np.arange(0, 0.5, 0.005)
    fz = np.where(t < 0.05, 0.1, np.minimum(10 * (t - 0.05), 1.5))  # contact at 50 ms, ramps 10 N/s to 1.5 N
    tr = np.column_stack([t, 0 * t, 0 * t, -fz, 0.01 * fz, 0 * t, 0 * t])
    f, contact = contexts.haptic_features(tr, z_threshold=0.5, window=0.2)
    feats = dict(zip(contexts.HAPTIC_FEATURES, f))
    assert contact
    assert feats["peak_force"] == pytest.approx(1.5)
    assert feats["rise_slope"] == pytest.approx(10.0, rel=0.05)
    assert feats["torque_ratio"] == pytest.approx(0.01)
    assert feats["fz_fraction"] == pytest.approx(1.0)
    assert feats["duration"] == pytest.approx(0.2, abs=0.006)
    # no contact: empty trace, or never above the threshold
    assert not contexts.haptic_features(contexts.trace_array([]))[1]
    assert not contexts.haptic_features(tr * [1, 1, 1, 0.1, 1, 1, 1])[1]
    assert contexts.trace_array(tr.ravel().tolist()).shape == tr.shape
    assert contexts.trace_array([1.0, 2.0]).shape == (0, 7)   # not a multiple of 7 rows: no trace


def test_visual_features_of_a_drawn_ellipse():
    import cv2
    rgb = np.zeros((100, 100, 3), np.uint8)
    mask = np.zeros((100, 100), np.uint8)
    cv2.ellipse(mask, (50, 50), (30, 10), 0, 0, 360, 1, -1)
    rgb[mask > 0] = (200, 100, 50)
    depth = np.full((100, 100), 0.3)
    depth[mask > 0] = 0.29
    f = dict(zip(contexts.VISUAL_FEATURES, contexts.visual_features(rgb, depth, mask > 0, 0.3, 0.001)))
    assert (f["mean_r"], f["mean_g"], f["mean_b"]) == (200, 100, 50)
    assert f["area_cm2"] == pytest.approx(np.pi * 3 * 1, rel=0.1)   # a rasterised ellipse includes its rim
    assert f["elongation"] == pytest.approx(1 - 10 / 30, abs=0.03)
    assert f["height_mm"] == pytest.approx(10.0)
    assert f["blobs"] == 1


# ---------------------------------------------------------------- templates

def test_templates_are_per_food_means_with_rotation_mean():
    from pipeline.stage import Stage
    from stages import library, reference, templates
    from stages.common.schema import INITIAL_ROTATION, SCHEMA_COLUMNS, from_paper_csv
    sp = from_paper_csv(pd.read_csv(reference.path("action_schema_data.csv")))
    out = invoke.call(Stage.from_module(templates.__name__), {"schema_points": sp})
    t = out["template_actions"]
    assert list(t.columns) == library.ACTION_COLUMNS
    assert len(t) == sp["Food"].nunique() == 13 and (t["kind"] == "template").all()
    jello = sp[sp["Food"] == "jello"]
    row = t[t["source_trial_id"] == "jello"].iloc[0]
    assert row["Grasp_Duration"] == pytest.approx(jello["Grasp_Duration"].mean())
    assert row["cluster_size"] == len(jello)
    mean = Rotation.from_euler("XYZ", jello[INITIAL_ROTATION].to_numpy()).mean()
    got = Rotation.from_euler("XYZ", row[INITIAL_ROTATION].to_numpy(float))
    assert (got.inv() * mean).magnitude() < 1e-9
    assert np.isfinite(t[SCHEMA_COLUMNS].to_numpy(float)).all()
    import yaml
    doc = yaml.safe_load(out["files"][templates.YAML_PATH])
    assert len(doc["actions"]) == 13 and len(doc["actions"][0]["pre_quat"]) == 4


def test_held_out_oracle_never_sees_the_scored_instance():
    from stages import online
    # arm 0 wins on instances 1-3 only because of instance 0's... no: arm 1 is best on instance 0 alone
    cube = np.array([[0, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0]], float)
    best = online.held_out_best(cube)
    # instance 0: the others (1, 2, 3) favour arm 0 (3/3); instance 3: the others favour arm 1 (3/3) over arm 0 (2/3)
    assert best.tolist() == [0, 0, 0, 1]
    # an in-sample oracle scores the best arm on the same data: 4/4 for arm 0 or arm 1 would need hindsight
    scored = cube[best, np.arange(4)].mean()
    assert scored == 0.5 < cube.mean(axis=1).max() + 1e-9


def test_bootstrap_schedule_draws_each_run_from_its_own_pool():
    from stages import online
    foods, inst = ["a", "b"], {"a": list(range(10)), "b": list(range(10))}
    used = [{(f, k) for _, _, f, k in online.schedule(foods, inst, 50, seed, resample=True)} for seed in (1, 2, 3)]
    # a bootstrap resample of 10 holds about 6.5 distinct instances: 50 rounds show them all and no others
    assert all(len({k for f, k in u if f == "a"}) < 10 for u in used)
    assert len({frozenset(u) for u in used}) == 3
    shared = {(f, k) for _, _, f, k in online.schedule(foods, inst, 50, 1)}
    assert len({k for f, k in shared if f == "a"}) == 10
    assert online.schedule(foods, inst, 5, 7, resample=True) == online.schedule(foods, inst, 5, 7, resample=True)


def test_hapticnet_crop_follows_ada_feeding():
    # a contact bump starting at sample 30 of a trace that has an approach before it, as on the robot
    fz = np.concatenate([np.full(30, 0.02), np.linspace(0.5, 3.0, 40), np.full(30, 2.5)])
    start, end = contexts.hapticnet_crop(-fz)
    assert start == 29 and end == len(fz)      # one sample before |fz| passes 10% of its 3 N peak, to the end
    # no sample above 10% of the peak for more than min_len samples, or nothing at all: the crop fails
    spike = np.zeros(100)
    spike[50:55] = 1.0
    assert contexts.hapticnet_crop(spike) is None
    assert contexts.hapticnet_crop(np.zeros(50)) is None and contexts.hapticnet_crop([]) is None
    t = np.arange(len(fz)) / 240.0
    tr = np.column_stack([t, 0 * t, 0 * t, -fz, 0 * t, 0 * t, 0 * t])
    f, ok = contexts.posthoc_features(tr)
    assert ok and dict(zip(contexts.HAPTIC_FEATURES, f))["peak_force"] == pytest.approx(3.0)
    assert contexts.posthoc_features(np.zeros((0, 7))) == (pytest.approx(np.zeros(6)), False)


def test_summary_intervals_are_across_runs():
    from stages import online_summary
    # three runs of two rounds: LinUCB reaches 80% in round 1, round 2, never; the oracle is 90%, 80%, 100%
    stops = pd.DataFrame({"run": [0, 1, 2] * 2, "policy": ["linucb"] * 3 + ["oracle"] * 3,
                          "stop_round": [0] * 6, "first_benchmark_round": [1, 2, 0, 1, 1, 1],
                          "round_success": [[0.8, 0.9], [0.5, 0.8], [0.5, 0.6], [0.9, 0.9], [0.8, 0.8], [1.0, 1.0]]})
    per = online_summary._per_run(stops)
    pol = online_summary._policies(per, stops, Stage.from_module("stages.online_summary").full_params({"interval": 0.95}),
                                   ["linucb", "oracle"], 0.95).set_index("policy")
    r = pol.loc["linucb"]
    assert r["runs"] == 3 and r["first_round_rate"] == pytest.approx(0.6)
    assert (r["first_round_low"], r["first_round_high"]) == (0.5, 0.8)     # run values, not a Wilson interval
    assert r["benchmark_round"] == 2 and r["benchmark_round_high"] == np.inf and r["runs_reaching_benchmark"] == 2 / 3
    assert r["optimum"] == pytest.approx(0.9) and r["optimum_low"] == pytest.approx(0.8)
    # paired per run: oracle 0.9, 0.8, 1.0 against LinUCB 0.85, 0.65, 0.55 over both rounds
    assert r["vs_linucb"] == 0 and pol.loc["oracle", "vs_linucb"] == pytest.approx((0.05 + 0.15 + 0.45) / 3)
    assert pol.loc["oracle", "worse_than_linucb"] == 0


def _crop_literal(z, thr_frac=0.1, inc=0.01, min_len=20, pad=10, lookahead=(15, 30), start=0):
    """ada_feeding's crop() sample by sample (hapticnet.py lines 53-129), with contexts.hapticnet_crop's repairs."""
    z = np.abs(np.asarray(z, float))
    if z.size == 0 or start >= z.size:
        return None
    zmax, zmin = z.max(), z.min()
    thr, flag, init, end = thr_frac * zmax, False, -1, -1
    while abs(end - init) <= min_len:
        for i in range(start, z.size):
            prev = flag
            if z[i] > thr:
                flag = True
                if not prev:
                    init = max(i - 1, start)
            elif not any(i + la < z.size and z[i + la] >= thr for la in lookahead):
                flag = False
                if prev:
                    end = i
            if prev and not flag:
                break
        if init < 0:
            break
        thr += inc
        if thr >= zmax:
            return None
    if init < 0:
        return None
    seg = z[init:end] if end > init else z[init:]
    if seg.size and seg.max() - seg.min() < 0.5 * (zmax - zmin):
        return None if end <= init else _crop_literal(z, thr_frac, inc, min_len, pad, lookahead, end + pad)
    return init, int(z.size)


def test_vectorised_crop_is_the_sample_loop():
    rng = np.random.default_rng(3)
    traces = [np.r_[np.zeros(rng.integers(0, 40)), rng.uniform(0, 3, rng.integers(1, 80)),
                    rng.normal(0, 0.2, rng.integers(0, 60))] for _ in range(150)]
    traces += [rng.normal(size=rng.integers(1, 120)) for _ in range(50)]
    got = [contexts.hapticnet_crop(z) for z in traces]
    assert got == [_crop_literal(z) for z in traces]
    assert 10 < sum(g is None for g in got) < len(got) - 10     # both outcomes are exercised


# ---------------------------------------------------------------- the learner alone, on a paper-shaped matrix

def test_linucb_learns_a_paper_shaped_matrix_with_food_separating_contexts():
    """The learner apart from the simulator: with a context that tells the foods apart (a food indicator), LinUCB
    (ada_feeding's defaults) reaches the 80% benchmark by round 10 and 90% of the optimum by rounds 13-15; with a
    context that carries no food (noise) it does neither, so the test can fail. Measured over 100 runs: 55.2% in
    round 1, 81.1% in round 10 (first round >= 80%), 91.9% of the optimum (91.8%) in rounds 13-15; with noise
    contexts 60.7% in round 10 and 71.4% of the optimum."""
    from stages import online
    m = online.paper_shaped_matrix()
    opt = m.max(axis=1).mean()
    food = online.synthetic_curves(m, lambda rng, n: np.repeat(np.eye(14), n, axis=0), "minmax").mean(axis=0)
    assert 0.45 < food[0] < 0.6                     # most actions work on most foods: about half in round 1
    assert (food[:10] >= 0.8).any()
    assert food[12:15].mean() >= 0.9 * opt
    noise = online.synthetic_curves(m, lambda rng, n: rng.normal(size=(14 * n, 8)), "minmax").mean(axis=0)
    assert not (noise[:10] >= 0.8).any() and noise[12:15].mean() < 0.8 * opt


# ---------------------------------------------------------------- the online stage on a known pool

def _toy_tables(n_inst=3):
    """Three foods, three medoid arms, one best arm per food (rates 1.0 vs 0.0), visual contexts that separate foods
    (mean colour, and each food its own a* histogram bin, which the policies' context holds)."""
    foods, arms = ["a_food", "b_food", "c_food"], ["A0", "A1", "A2"]
    pool, vis = [], []
    for fi, f in enumerate(foods):
        for k in range(n_inst):
            vis.append({"food": f, "trial": k, "seed": k, **{c: 0.0 for c in contexts.VISUAL_FEATURES},
                        "mean_r": 50.0 * fi + k, "area_cm2": 3.0 * (fi == 1), f"lab_a_h{fi}": 1.0,
                        "mask_pixels": 10, "view_png": b""})
            for ai, a in enumerate(arms + ["T_a", "T_b"]):
                ok = (ai == fi) if ai < 3 else (a == "T_a" and f == "a_food")
                pool.append({"food": f, "action": a, "kind": "medoid" if ai < 3 else "template", "trial": k,
                             "seed": k, "success": ok, "failure": "" if ok else "failed attempt", "contact": True,
                             "haptic_source": "contact_trace",
                             **dict(zip(contexts.HAPTIC_FEATURES, [1.0 + ai, 2.0, 0.1, 1.0, 0.5, 0.2]))})
    acts = pd.DataFrame({"action": arms, "kind": "medoid"})
    tmpl = pd.DataFrame({"action": ["T_a", "T_b"], "source_trial_id": ["afood", "bfood"]})
    # renders of every food, disjoint from the pool's: a_food and b_food are training foods, c_food is not
    train = pd.DataFrame([{"food": f, "render": i, "seed": 100 + i, **{c: 0.0 for c in contexts.VISUAL_FEATURES},
                           "mean_r": 50.0 * fi + i % 3, "area_cm2": 3.0 * (fi == 1), f"lab_a_h{fi}": 1.0,
                           "mask_pixels": 10}
                          for fi, f in enumerate(foods) for i in range(6)])
    return {"online_pool": pd.DataFrame(pool), "visual_contexts": pd.DataFrame(vis), "actions": acts,
            "template_actions": tmpl, "context_training": train,
            "online_runs": pd.DataFrame({"run": [0, 1], "seed": [11, 12]})}


def test_online_stage_on_a_known_pool():
    from stages import online
    out = run_stage(online, _toy_tables(), {"max_rounds": 12})
    tr = out["online_trials"]
    assert len(tr) == 2 * 7 * 12 * 3
    per = tr.groupby("policy")["success"].mean()
    assert per["oracle"] == 1.0
    assert per["random"] < 0.6
    late = tr[tr["round"] > 6].groupby("policy")["success"].mean()
    assert late["linucb"] > 0.9 and late["linucb_posthoc"] > 0.9
    # classified template: a classifier trained on a_food's and b_food's renders; c_food (no training food of its
    # own) is given the nearer one, b_food (mean_r 100 against 50 and 0), whose template fails on it
    tm = out["online_template_map"]
    assert len(tm) == 3 * 3 and set(tm.loc[tm["food"] == "a_food", "template"]) == {"T_a"}
    assert tm.loc[tm["food"] != "c_food", "correct"].all() and not tm.loc[tm["food"] == "c_food", "correct"].any()
    assert set(tm.loc[tm["food"] == "c_food", "predicted"]) == {"bfood"}
    ct = tr[tr["policy"] == "classified_template"]
    assert set(ct.loc[ct["food"] == "b_food", "action"]) == {"T_b"}
    assert ct.loc[ct["food"] == "a_food", "success"].all() and not ct.loc[ct["food"] != "a_food", "success"].any()
    cl = out["online_classifier"]
    cv = cl[cl["split"] == "cv"]
    assert cv["count"].sum() == 12 and (cv["true"] == cv["predicted"]).all()
    st = out["online_stops"]
    assert (st.loc[st["policy"] == "oracle", "stop_round"] == 1).all()
    w = out["online_weights"]
    assert set(w["policy"]) == {"linucb", "linucb_posthoc", "epsilon_greedy", "random"}
    assert len(w) == 2 * 4 * 3 * (1 + len(contexts.CONTEXT_SETS["lab_texture_depth"][0]))
    # deterministic, and each run does not depend on which other runs share its task
    again = run_stage(online, _toy_tables(), {"max_rounds": 12})
    pd.testing.assert_frame_equal(out["online_trials"], again["online_trials"])
    t1 = _toy_tables()
    t1["online_runs"] = t1["online_runs"].iloc[1:]
    only1 = run_stage(online, t1, {"max_rounds": 12})["online_trials"]
    pd.testing.assert_frame_equal(only1.reset_index(drop=True),
                                  tr[tr["run"] == 1].reset_index(drop=True))


def test_online_stage_excludes_a_food_with_an_incomplete_pool():
    from stages import online
    t = _toy_tables()
    pool = t["online_pool"]
    t["online_pool"] = pool[~((pool["food"] == "c_food") & (pool["action"] == "A1") & (pool["trial"] == 2))]
    out = run_stage(online, t, {"max_rounds": 2})
    assert set(out["online_trials"]["food"]) == {"a_food", "b_food"}
    ex = out["exclusions"]
    assert ex["key"].tolist() == ["c_food"] and ex["key_kind"].iloc[0] == "food"
    assert ex["rule"].iloc[0] == "pool_incomplete" and "trial_id" not in ex   # a food, not a trial


# ---------------------------------------------------------------- through the runner

def test_small_online_run_through_the_runner(tmp_path):
    """The paper's schema points, two foods, two templates, one trial each: Experiment 1 with templates, contexts,
    the online runs, the summary and the report page, through the runner; a second run does nothing."""
    from pipeline import catalog
    from pipeline.runner import RunConfig, Runner
    from stages import reference
    ov = {"food_models": {"only_foods": ["broccoli", "jello"]},
          "shared": {"sim_hold_time": 0.5, "sim_trials": 1},
          "templates": {"min_points": 34},   # broccoli (35 points) and riceandbeans (34) only: a small grid
          "online_pool": {"training_renders": 3},
          "online_runs": {"runs": 3}, "online": {"max_rounds": 4}}
    cfg = RunConfig(data=tmp_path / "data", raw=tmp_path / "no-raw", reports=tmp_path / "reports",
                    manifests=tmp_path / "man", workers=1, schema_csv=reference.path("action_schema_data.csv"),
                    overrides=json.loads(json.dumps(ov)))
    m = Runner(cfg, log=lambda *a: None).run(["report_online"])
    assert {"templates", "template_rollouts", "online_pool", "online", "online_summary", "report_online"} <= set(
        m["executed"])
    tmpl = catalog.load("template_actions", cfg.data)
    assert sorted(tmpl["source_trial_id"]) == ["broccoli", "riceandbeans"]
    tr = catalog.load("template_rollouts", cfg.data)
    ro = catalog.load("rollouts", cfg.data)
    assert len(tr) == 2 * 2 * 1
    # the templates met the same food instances as the medoids
    assert set(zip(tr["food"], tr["trial"], tr["seed"])) == set(zip(ro["food"], ro["trial"], ro["seed"]))
    vis = catalog.load("visual_contexts", cfg.data)
    assert len(vis) == 2 and (vis["mask_pixels"] > 50).all()
    train = catalog.load("context_training", cfg.data)
    assert len(train) == 2 * 3 and not set(train["seed"]) & set(vis["seed"])
    pool = catalog.load("online_pool", cfg.data)
    assert (pool["haptic_source"] == "contact_trace").all() and pool["contact"].any()
    cropped = pool[pool["posthoc_ok"]]     # ada_feeding's crop succeeded: features of the cropped trace
    assert len(cropped) and (cropped["peak_force"] > 0).all() and (cropped["duration"] > 0).all()
    assert (pool.loc[~pool["posthoc_ok"], contexts.HAPTIC_FEATURES] == 0).all().all()
    trials = catalog.load("online_trials", cfg.data)
    assert len(trials) == 3 * 7 * 4 * 2
    assert set(trials.loc[trials["policy"] == "linucb", "action"]) <= {f"A{i}" for i in range(11)}
    rounds = catalog.load("online_rounds", cfg.data)
    assert ((rounds["low"] <= rounds["rate"]) & (rounds["rate"] <= rounds["high"])).all()
    assert (rounds["runs"] == 3).all()
    # one training food the simulator renders (broccoli): every instance gets its template, jello wrongly
    tm = catalog.load("online_template_map", cfg.data)
    assert set(tm["predicted"]) == {"broccoli"} and tm.set_index("food")["correct"].to_dict() == {
        "broccoli": True, "jello": False}
    cmp = catalog.load("library_comparison", cfg.data)
    assert {"medoids", "templates", "baselines"} <= set(cmp["family"])
    page = (cfg.reports / "online.html").read_bytes()
    assert page.count(b"data:image/png") >= 4 and b"Compared with the paper" in page
    assert (cfg.data / "library" / "template_library.yaml").exists()
    again = Runner(cfg, log=lambda *a: None).run(["report_online"])
    assert set(again["executed"]) <= {"schema_csv"}   # the CSV is always read; no stage reran
