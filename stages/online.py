"""Stage online: learning online which action suits a food (the paper's Experiment 2), replayed in simulation.

Procedure (paper Sec. 6.1, ada_feeding_action_select's policies): a round is one trial of every test food, in an order
drawn per round; the arms are the library's medoid actions (`arms`); the loss is 1 - success. A run lasts max_rounds
rounds; the paper's stop rule (a round above stop_success) is recorded per run (`stop_round`, rows after it
`after_stop`) and, with `stop` true, ends the run there.

Evaluation by replay of the Experiment 1 pool. Every action was simulated on the same seeded food instances (trial k
of a food is one perturbed piece), so for each (food, instance) the outcome of *every* arm is known: a full-information
pool. A replayed trial draws a food instance, shows the policy that instance's visual context, and returns the chosen
arm's outcome and post hoc context on that very instance; the instance is drawn independently of the policy, so no
logged action has to match (Li et al.'s rejection replay is needed only when one arm per context was logged).

Replicates (`pool`): with "bootstrap" (the default) each run first draws its own pool, a bootstrap resample of every
food's instances (stable_seed(run seed, "pool", food)), and its trials draw from it, so the runs differ in their pools
as independent experiments would, and intervals across runs carry the pool's sampling error (online_summary). With
"shared" every run replays the whole pool: its runs are then not replicates (they share every outcome). All policies
of a run see the same food order and instances (common random numbers).

Policies (`policies`):
- linucb: LinUCB on the visual context (lambda, alpha), ada_feeding's LinUCBPolicy;
- linucb_posthoc: the same, the haptic post hoc context joined as in ada_feeding (lambda_posthoc); a trial whose
  post hoc crop failed (online_pool `posthoc_ok` False) is not learned from, as ada_feeding's report_callback refuses
  it ("Bad Posthoc");
- epsilon_greedy: greedy on the ridge model with probability 1 - epsilon, uniform otherwise (importance-weighted
  updates, as ada_feeding's);
- random: a uniform arm;
- oracle: the ceiling, unbiased: for a trial on instance k, the arm with the best success on the food's *other*
  instances (held_out_best; ties to the earlier arm), so its choice never sees the outcome it is scored on (an arm
  picked and scored on the same pool overstates the optimum); with one instance per food it can only be in-sample;
- random_template: a uniform template action (SCONE's Rand. Template);
- classified_template: SCONE's Classified Template: a scikit-learn classifier (food_classifier: logistic regression
  on standardised visual features) trained on `context_training`, the renders of the demonstration foods the
  simulator models (seeds no pool instance has), predicts a training food for each pool instance of each test food,
  and the trial uses that food's template. It can be wrong; a test food with no training food of its own always
  gets another's. The predictions are `online_template_map`, the confusion counts `online_classifier`.
Ties of a fresh model (every arm equal) are broken at random from the run's seed, not toward the first arm.

Context vectors (`context`, contexts.CONTEXT_SETS): x = feature_scale * [1, features], the features of
"lab_texture_depth" (CIELAB histograms, texture, depth profile) min-max scaled to [0, 1] over every pool instance, or
of "basic" (the 8 hand-made features) as z-scores. Min-max keeps the foods' contexts a positive part in common, so
that a failure on one food informs the arm's estimate on the others, as a raw food indicator does; z-scores make
different foods' contexts nearly orthogonal, and on a paper-shaped matrix the learner then needs 14 rounds instead
of 9-10 for 80% (benchmarks/bench_online.py). Post hoc z = feature_scale * z-scores of HAPTIC_FEATURES (no bias term,
as ada_feeding). The scale puts |x|^2 near 1e4-1e5, like ada_feeding's ColorContext (RGB 0..255), so that lambda =
1000 is the mild prior it is there.

Outputs
- online_trials: run, round, position, food, instance, policy, action, success, after_stop, context (the policies'
  features, raw units), posthoc (haptic features, raw units);
- online_stops: per (run, policy) the per-round success and the first round above stop_success and >= benchmark;
- online_weights: per (run, policy, action, feature) the learned linear loss model at the end of the run;
- online_template_map: per (test food, pool instance) its own training food ("" if none), the predicted one, the
  template used and whether the prediction was right;
- online_classifier: confusion counts (split "cv": stratified k-fold on the training renders; "test": the pool
  instances, true = the test food).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import contexts, criteria
from stages.common.schema import normalise_food
from stages.common.sim.executor import stable_seed

POLICIES = ["linucb", "linucb_posthoc", "epsilon_greedy", "random", "oracle", "random_template", "classified_template"]
LINEAR = {"linucb", "linucb_posthoc", "epsilon_greedy", "random"}
STAGE = {
    "name": "online",
    "inputs": ["online_runs", "online_pool", "visual_contexts", "context_training", "actions", "template_actions"],
    "outputs": ["online_trials", "online_stops", "online_weights", "online_template_map", "online_classifier"],
    "fan_out_by": "run",
    "fan_out_from": "online_runs",
    "shared": ["benchmark", "cv_folds"],   # online_stops' first_benchmark_round: the first round with mean success >= it
    "params": {
        "policies": POLICIES,          # the policies every run plays, in order (each described in stages/online.py)
        "arms": "medoids",             # "medoids" (the paper) | "medoids+baselines"
        "max_rounds": 15,              # long enough for the paper's "near the optimum by round 13"
        "stop_success": 0.9,           # the paper's stop rule: a round above this
        "stop": False,                 # true: end the run at the stop rule; false: record it and go on
        "lambda": 1000.0,              # ada_feeding: context L2 regularisation
        "lambda_posthoc": 1.0,         # ada_feeding: post hoc damping (0 or 1 there)
        "alpha": 0.01,                 # ada_feeding: LinUCB exploration
        "epsilon": 0.1,                # ada_feeding: epsilon-greedy
        "feature_scale": 100.0,        # x = this * [1, features], post hoc z = this * z-scores: |x|^2 near 1e4-1e5
        "context": "lab_texture_depth",  # the policies' visual context: contexts.CONTEXT_SETS ("basic": the 8 z-scores)
        # "bootstrap": each run replays its own resample of every food's instances; "shared": every run replays the
        # whole pool (runs are then not replicates)
        "pool": "bootstrap",
    },
}
# Simulated test foods whose training-set folder has another name (stages.common.schema.normalise_food does the rest).
TRAINING_NAMES = {"mashed_potatoes": "mashedpotatoes", "donut_holes": "donutholes", "rice": "riceandbeans"}
TRIAL_COLUMNS = ["run", "round", "position", "food", "instance", "policy", "action", "success", "after_stop",
                 "context", "posthoc"]
MAP_COLUMNS = ["food", "instance", "training_food", "predicted", "template", "correct"]
CLASSIFIER_COLUMNS = ["split", "true", "predicted", "count"]


def _training_name(food: str) -> str:
    return TRAINING_NAMES.get(food, normalise_food(food.replace("_", "")))


def food_classifier():
    """SCONE's classifier of the food category, here a multinomial logistic regression on standardised visual
    features (deterministic: lbfgs, no random state)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    return make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))


def classify(training: pd.DataFrame, templates: pd.DataFrame, test: dict, folds: int, seed: int = 0):
    """The classified template's classifier: trained on the renders of the training foods (demonstration foods with
    a template that the simulator also models), it predicts a training food for each test instance.

    training: context_training rows (food, features); test: food -> (n, features) visual features of its pool
    instances. Returns (per test food the predicted training food of each instance, the confusion counts: split "cv"
    (stratified k-fold on the training renders) and "test" (every pool instance, true = the test food))."""
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    names = set(templates["source_trial_id"].astype(str))
    tr = training.assign(label=training["food"].map(_training_name))
    tr = tr[tr["label"].isin(names)].sort_values(["label", "render"])
    X, y = tr[contexts.VISUAL_FEATURES].to_numpy(float), tr["label"].to_numpy(str)
    labels = sorted(set(y))
    conf = []
    if len(labels) >= 2:
        k = int(min(folds, pd.Series(y).value_counts().min()))
        clf = food_classifier()
        if k >= 2:
            cv = StratifiedKFold(k, shuffle=True, random_state=seed)
            pred = cross_val_predict(clf, X, y, cv=cv)
            conf += [("cv", t, q) for t, q in zip(y, pred)]
        clf.fit(X, y)
        predict = clf.predict
    elif labels:   # one training food: every instance is "classified" as it
        predict = lambda v: np.full(len(v), labels[0])   # noqa: E731
    else:
        return {}, pd.DataFrame(columns=CLASSIFIER_COLUMNS)
    out = {f: np.asarray(predict(v), dtype=object) for f, v in test.items()}
    conf += [("test", f, q) for f, pr in out.items() for q in pr]
    c = pd.DataFrame(conf, columns=["split", "true", "predicted"])
    c = c.groupby(["split", "true", "predicted"], sort=True).size().rename("count").reset_index()
    return out, c[CLASSIFIER_COLUMNS]


def encode(raw: np.ndarray, all_raw: np.ndarray, encoding: str) -> np.ndarray:
    """Features as the policies see them: z-scores, or min-max to [0, 1], both over every pool instance."""
    if encoding == "zscore":
        mu, sd = contexts.standardiser(all_raw)
        return (raw - mu) / sd
    lo, hi = all_raw.min(axis=0), all_raw.max(axis=0)
    return (raw - lo) / np.where(hi - lo > 1e-12, hi - lo, 1.0)


def held_out_best(cube: np.ndarray) -> np.ndarray:
    """Per instance k the arm with the best success over the food's other instances (ties to the earlier arm):
    the oracle's choice never sees the outcome it is scored on. cube: (arms, instances) of 0/1."""
    n = cube.shape[1]
    if n < 2:
        return np.full(n, int(np.argmax(cube[:, 0]))) if n else np.zeros(0, int)
    loo = (cube.sum(axis=1, keepdims=True) - cube) / (n - 1)
    return np.argmax(loo, axis=0)


def _prepare(tables, p):
    pool, vis = tables["online_pool"], tables["visual_contexts"]
    acts, tmpl = tables["actions"], tables["template_actions"]
    training = tables.get("context_training")
    if training is None:
        training = pd.DataFrame(columns=["food", "render"] + contexts.VISUAL_FEATURES)
    kinds = ("medoid", "baseline") if p["arms"] == "medoids+baselines" else ("medoid",)
    if p["arms"] not in ("medoids", "medoids+baselines"):
        raise ValueError(f"online.arms must be 'medoids' or 'medoids+baselines' (got {p['arms']!r})")
    if p["context"] not in contexts.CONTEXT_SETS:
        raise ValueError(f"online.context must be one of {sorted(contexts.CONTEXT_SETS)} (got {p['context']!r})")
    if p["pool"] not in ("bootstrap", "shared"):
        raise ValueError(f"online.pool must be 'bootstrap' or 'shared' (got {p['pool']!r})")
    names, encoding = contexts.CONTEXT_SETS[p["context"]]
    arms = acts.loc[acts["kind"].isin(kinds), "action"].tolist()
    templates = tmpl["action"].tolist()
    everything = arms + [t for t in templates if t not in arms]
    foods = sorted(set(vis["food"]) & set(pool["food"]))
    excl = []
    cube, haptic, ctx, posthoc_raw, ctx_raw, instances, vis_raw, haptic_ok = {}, {}, {}, {}, {}, {}, {}, {}
    hap = pool[contexts.HAPTIC_FEATURES].to_numpy(float)
    h_mu, h_sd = contexts.standardiser(hap[pool["action"].isin(arms).to_numpy()] if len(pool) else hap)
    v_all = vis[names].to_numpy(float)
    scale = float(p["feature_scale"])
    kept = []
    for f in foods:
        vf = vis[vis["food"] == f].sort_values("trial")
        inst = vf["trial"].astype(int).tolist()
        pf = pool[pool["food"] == f]
        idx = {(a, int(t)): i for i, (a, t) in enumerate(zip(pf["action"], pf["trial"]))}
        missing = [(a, t) for a in everything for t in inst if (a, t) not in idx]
        if any(a in arms for a, _ in missing) or not inst:
            excl.append({"key": f, "key_kind": "food", "rule": "pool_incomplete", "file": "", "value": float(len(missing)),
                         "threshold": 0.0, "reason": f"{f}: no rollout for " + ", ".join(f"{a}#{t}" for a, t in
                                                                                         missing[:6])})
            continue
        kept.append(f)
        instances[f] = inst
        raw = vf[names].to_numpy(float)
        ctx_raw[f] = raw
        vis_raw[f] = vf[contexts.VISUAL_FEATURES].to_numpy(float)
        ctx[f] = scale * np.column_stack([np.ones(len(raw)), encode(raw, v_all, encoding)])
        s = np.full((len(everything), len(inst)), np.nan)
        h = np.zeros((len(everything), len(inst), len(contexts.HAPTIC_FEATURES)))
        hr = np.zeros_like(h)
        succ, hf = pf["success"].to_numpy(bool), pf[contexts.HAPTIC_FEATURES].to_numpy(float)
        for ai, a in enumerate(everything):
            for ti, t in enumerate(inst):
                i = idx.get((a, t))
                if i is not None:
                    s[ai, ti] = float(succ[i])
                    hr[ai, ti] = hf[i]
                    h[ai, ti] = scale * (hf[i] - h_mu) / h_sd
        okp = np.ones((len(everything), len(inst)), bool)
        if "posthoc_ok" in pf.columns:
            pok = pf["posthoc_ok"].to_numpy(bool)
            for ai, a in enumerate(everything):
                for ti, t in enumerate(inst):
                    i = idx.get((a, t))
                    if i is not None:
                        okp[ai, ti] = pok[i]
        cube[f], haptic[f], posthoc_raw[f], haptic_ok[f] = s, h, hr, okp
    arm_idx = [everything.index(a) for a in arms]
    oracle = {f: np.asarray(arm_idx)[held_out_best(cube[f][arm_idx])] for f in kept}
    predicted, confusion = classify(training, tmpl, vis_raw, int(p["cv_folds"]))
    by_name = dict(zip(tmpl["source_trial_id"].astype(str), tmpl["action"]))
    rows, cls = [], {}
    for f in kept:
        twin = _training_name(f) if _training_name(f) in by_name else ""
        pr = predicted.get(f, np.array([""] * len(instances[f]), dtype=object))
        cls[f] = [everything.index(by_name[q]) if q in by_name and by_name[q] in everything else -1 for q in pr]
        rows += [{"food": f, "instance": t, "training_food": twin, "predicted": q, "template": by_name.get(q, ""),
                  "correct": bool(twin and q == twin)} for t, q in zip(instances[f], pr)]
    return dict(arms=arms, templates=[t for t in templates if t in everything], everything=everything, foods=kept,
                cube=cube, haptic=haptic, haptic_ok=haptic_ok, ctx=ctx, ctx_raw=ctx_raw, posthoc_raw=posthoc_raw, instances=instances,
                oracle=oracle, classified=cls, context_names=names,
                template_map=pd.DataFrame(rows, columns=MAP_COLUMNS), classifier=confusion), excl


def schedule(foods: list[str], instances: dict, rounds: int, seed: int, resample: bool = False
             ) -> list[tuple[int, int, str, int]]:
    """(round, position, food, instance index) of every trial of a run: a fresh food order per round.

    resample: the run's own pool is first drawn, a bootstrap resample of every food's instances (as many as the
    pool has, with replacement), and the run's trials draw from it; otherwise from the whole pool."""
    rng = np.random.default_rng(stable_seed(seed, "schedule"))
    own = {f: (np.random.default_rng(stable_seed(seed, "pool", f)).integers(len(instances[f]), size=len(instances[f]))
               if resample else np.arange(len(instances[f]))) for f in foods}
    out = []
    for r in range(rounds):
        for pos, fi in enumerate(rng.permutation(len(foods))):
            f = foods[fi]
            out.append((r + 1, pos, f, int(own[f][rng.integers(len(own[f]))])))
    return out


def play(policy: str, sched, data, p, seed: int):
    """Run one policy through a schedule. Returns per-trial (action index, success) and the final linear model."""
    rng = np.random.default_rng(stable_seed(seed, "policy", policy))
    every = data["everything"]
    arms = [every.index(a) for a in data["arms"]]
    tmpl = [every.index(a) for a in data["templates"]]
    if policy in ("random_template", "classified_template") and not tmpl:
        raise ValueError("template policies need template actions (template_actions is empty)")
    if policy == "classified_template" and any(min(v, default=0) < 0 for v in data["classified"].values()):
        raise ValueError("classified_template needs a training food the simulator renders (context_training has "
                         "no food that is also a demonstration food)")
    K = len(arms)
    d = next(iter(data["ctx"].values())).shape[1]
    model = contexts.LinearModel(K, d, len(contexts.HAPTIC_FEATURES), p["lambda"], p["lambda_posthoc"],
                                 use_posthoc=policy == "linucb_posthoc") if policy in LINEAR else None
    eps = float(p["epsilon"])
    out = []
    for _, _, f, k in sched:
        x = data["ctx"][f][k]
        prob = 1.0
        if model is not None:
            j, prob = contexts.choose(policy, model, x, rng, float(p["alpha"]), eps)
            a = arms[j]
        elif policy == "oracle":
            a = int(data["oracle"][f][k])       # best on the food's other instances
        elif policy == "random_template":
            a = tmpl[int(rng.integers(len(tmpl)))]
        elif policy == "classified_template":
            a = data["classified"][f][k]        # the template of the training food predicted for this instance
        else:
            raise ValueError(f"unknown policy {policy!r} (known: {', '.join(POLICIES)})")
        success = bool(data["cube"][f][a, k] == 1.0)
        # ada_feeding refuses the report of a trial whose post hoc crop failed ("Bad Posthoc"): no update
        if model is not None and (policy != "linucb_posthoc" or data["haptic_ok"][f][a, k]):
            model.update(j, x, 1.0 - float(success), data["haptic"][f][a, k], prob)
        out.append((a, success))
    return out, model


def run(tables, params):
    p = dict(params)   # complete: defaults and shared values (pipeline.invoke, the runner)
    data, excl = _prepare(tables, p)
    rounds = int(p["max_rounds"])
    trials, stops, weights = [], [], []
    if data["foods"] and data["arms"]:
        nf = len(data["foods"])
        names = ["bias"] + list(data["context_names"])
        for run_row in tables["online_runs"].sort_values("run").to_dict("records"):
            run_id, seed = int(run_row["run"]), int(run_row["seed"])
            sched = schedule(data["foods"], data["instances"], rounds, seed, resample=p["pool"] == "bootstrap")
            for policy in p["policies"]:
                res, model = play(policy, sched, data, p, seed)
                succ = np.array([s for _, s in res], dtype=float).reshape(rounds, nf)
                rate = succ.mean(axis=1)
                above = np.flatnonzero(rate > float(p["stop_success"]))
                stop_round = int(above[0] + 1) if len(above) else 0
                bench = np.flatnonzero(rate >= float(p["benchmark"]))
                last = stop_round if (p["stop"] and stop_round) else rounds
                stops.append({"run": run_id, "policy": policy, "rounds_played": last, "stop_round": stop_round,
                              "first_benchmark_round": int(bench[0] + 1) if len(bench) else 0,
                              "round_success": rate[:last].round(6).tolist()})
                for (r, pos, f, k), (a, s) in zip(sched, res):
                    if r > last:
                        break
                    trials.append({"run": run_id, "round": r, "position": pos, "food": f,
                                   "instance": data["instances"][f][k], "policy": policy,
                                   "action": data["everything"][a], "success": s,
                                   "after_stop": bool(stop_round and r > stop_round),
                                   "context": data["ctx_raw"][f][k].tolist(),
                                   "posthoc": data["posthoc_raw"][f][a, k].tolist()})
                if model is not None:
                    for ai, a in enumerate(data["arms"]):
                        for fi, name in enumerate(names):
                            weights.append({"run": run_id, "policy": policy, "action": a, "feature": name,
                                            "weight": float(model.theta[ai, fi])})
    first = 0 in set(tables["online_runs"]["run"])
    out = {"online_trials": pd.DataFrame(trials, columns=TRIAL_COLUMNS),
           "online_stops": pd.DataFrame(stops, columns=["run", "policy", "rounds_played", "stop_round",
                                                        "first_benchmark_round", "round_success"]),
           "online_weights": pd.DataFrame(weights, columns=["run", "policy", "action", "feature", "weight"]),
           # the same for every run: emitted by the task of the first run only, so each table has it once
           "online_template_map": data["template_map"] if first else data["template_map"].iloc[:0],
           "online_classifier": data["classifier"] if first else data["classifier"].iloc[:0]}
    if excl and first:
        out["exclusions"] = pd.DataFrame(excl)
    return out


# ---------------------------------------------------------------- the learner apart from the simulator

PAPER_FOODS = ["banana", "broccoli", "carrot", "donut_holes", "fries", "grape", "jello", "kiwi", "mashed_potatoes",
               "noodles", "rice", "sandwich", "spinach", "strawberry"]


def paper_shaped_matrix() -> np.ndarray:
    """Success of 11 actions on PAPER_FOODS shaped like the paper's Experiment 1 (Fig. 3 left): firm foods good on
    five actions (85-95%), the three soft ones on two scooping actions (90%, 80%), jello on one (90%), spinach on one
    (70%); the rest 55% on firm foods, 15% on soft ones, 5-10% on jello and spinach. Optimum 91.8%."""
    m = np.full((14, 11), 0.55)
    for f in ("mashed_potatoes", "noodles", "rice"):
        m[PAPER_FOODS.index(f)] = 0.15
        m[PAPER_FOODS.index(f), [7, 9]] = [0.9, 0.8]
    for f in ("banana", "broccoli", "carrot", "donut_holes", "fries", "grape", "kiwi", "sandwich", "strawberry"):
        m[PAPER_FOODS.index(f), [0, 1, 2, 4, 6]] = [0.95, 0.9, 0.9, 0.85, 0.9]
    m[PAPER_FOODS.index("jello")] = 0.05
    m[PAPER_FOODS.index("jello"), 5] = 0.9
    m[PAPER_FOODS.index("spinach")] = 0.1
    m[PAPER_FOODS.index("spinach"), 3] = 0.7
    return m


def synthetic_curves(m: np.ndarray, raw_context, encoding: str, params: dict | None = None, runs: int = 100,
                     rounds: int = 15, n: int = 10, policy: str = "linucb") -> np.ndarray:
    """(runs x rounds) success of a policy through schedule and play on Bernoulli outcomes of the success matrix m
    (foods x arms), each run with its own pool of n instances per food. raw_context(rng, n) -> (foods * n, d) raw
    features, food-major; they are encoded as the stage encodes the visual context."""
    p = {**criteria.DEFAULTS, **STAGE["params"], **(params or {})}
    K = m.shape[1]
    arms = [f"A{i}" for i in range(K)]
    foods = [f"f{i:02d}" for i in range(m.shape[0])]
    out = np.zeros((runs, rounds))
    for r in range(runs):
        rng = np.random.default_rng(stable_seed(r, "synthetic pool"))
        raw = np.asarray(raw_context(rng, n), dtype=float)
        x = float(p["feature_scale"]) * np.column_stack([np.ones(len(raw)), encode(raw, raw, encoding)])
        data = {"arms": arms, "templates": [], "everything": arms, "foods": foods, "oracle": {}, "classified": {},
                "instances": {f: list(range(n)) for f in foods},
                "cube": {f: (rng.random((K, n)) < m[i][:, None]).astype(float) for i, f in enumerate(foods)},
                "haptic": {f: np.zeros((K, n, len(contexts.HAPTIC_FEATURES))) for f in foods},
                "haptic_ok": {f: np.ones((K, n), bool) for f in foods},
                "ctx": {f: x[i * n:(i + 1) * n] for i, f in enumerate(foods)}}
        res, _ = play(policy, schedule(foods, data["instances"], rounds, r), data, p, r)
        out[r] = np.array([s for _, s in res], dtype=float).reshape(rounds, len(foods)).mean(axis=1)
    return out
