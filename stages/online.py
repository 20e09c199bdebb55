"""Stage online: learning online which action suits a food (the paper's Experiment 2), replayed in simulation.

Procedure (paper Sec. 6.1, ada_feeding_action_select's policies): a round is one trial of every test food, in an order
drawn per round; the arms are the library's medoid actions (`arms`); the loss is 1 - success. A run lasts max_rounds
rounds; the paper's stop rule (a round above stop_success) is recorded per run (`stop_round`, rows after it
`after_stop`) and, with `stop` true, ends the run there (the curves then pool fewer runs per late round).

Evaluation by replay of the Experiment 1 pool. Every action was simulated on the same seeded food instances (trial k
of a food is one perturbed piece), so for each (food, instance) the outcome of *every* arm is known: a full-information
pool. A replayed trial draws the food instance uniformly from the pool's instances of that food (with replacement,
from the run's seed), shows the policy that instance's visual context, and returns the chosen arm's outcome and post
hoc context on that very instance. Because the instance is drawn independently of the policy, and the outcome of each
arm on it is a rollout of that arm on a food drawn from the same perturbation distribution, the chosen arm's success
has, given the pool, exactly the expected value of a fresh rollout of that arm on that food (its pool rate), whatever
the policy did before: no logged action has to match (Li et al.'s rejection replay is needed only when one arm per
context was logged). What replay does not reproduce is fresh noise: with n instances per food the pool rate is itself
an estimate (n = rollouts.trials), and runs share instances, so run-to-run spread is smaller than on a robot. Use
`--set rollouts.trials=10` (the paper's grid) for a larger pool. All policies of a run see the same food order and
instances (common random numbers), so their differences are not sampling noise of the schedule.

Policies (`policies`):
- linucb: LinUCB on the visual context (lambda, alpha), ada_feeding's LinUCBPolicy;
- linucb_posthoc: the same, the haptic post hoc context joined as in ada_feeding (lambda_posthoc);
- epsilon_greedy: greedy on the ridge model with probability 1 - epsilon, uniform otherwise (importance-weighted
  updates, as ada_feeding's);
- random: a uniform arm;
- oracle: the best arm per food of the pool (the Experiment 1 grid: highest success, ties to the earlier arm), known
  in advance: the ceiling;
- random_template: a uniform template action (SCONE's Rand. Template);
- classified_template: the template of the food's class (SCONE's Classified Template): the training food of the same
  name (aliases in TRAINING_NAMES), else the one named in template_map, else the template of the name-matched test
  food nearest in mean visual context (z-scores), the "nearest training food by visual context". The mapping used
  is in `online_template_map`.
Ties of a fresh model (every arm equal) are broken at random from the run's seed, not toward the first arm.

Context vectors: x = feature_scale * [1, z-scores of VISUAL_FEATURES] (z-scores over every pool instance: image
statistics, no outcomes); post hoc z = feature_scale * z-scores of HAPTIC_FEATURES (no bias term, as ada_feeding). The
scale puts |x|^2 near 1e5, like ada_feeding's ColorContext (RGB 0..255), so that lambda = 1000 is the mild prior it is
there; with unit-norm features lambda = 1000 would make the model count failures instead of regressing them.

Outputs
- online_trials: run, round, position, food, instance, policy, action, success, after_stop, context (visual features,
  raw units), posthoc (haptic features, raw units);
- online_stops: per (run, policy) the per-round success and the first round above stop_success and >= benchmark;
- online_weights: per (run, policy, action, feature) the learned linear loss model at the end of the run;
- online_template_map: per test food the template classified_template uses and by which rule.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import contexts
from stages.common.schema import normalise_food
from stages.common.sim.executor import stable_seed

POLICIES = ["linucb", "linucb_posthoc", "epsilon_greedy", "random", "oracle", "random_template", "classified_template"]
LINEAR = {"linucb", "linucb_posthoc", "epsilon_greedy", "random"}
STAGE = {
    "name": "online",
    "inputs": ["online_runs", "online_pool", "visual_contexts", "actions", "template_actions"],
    "outputs": ["online_trials", "online_stops", "online_weights", "online_template_map"],
    "partition_by": "run",
    "trials_from": "online_runs",
    "params": {
        "policies": POLICIES,
        "arms": "medoids",             # "medoids" (the paper) | "medoids+baselines"
        "max_rounds": 15,              # long enough for the paper's "near the optimum by round 13"
        "stop_success": 0.9,           # the paper's stop rule: a round above this
        "stop": False,                 # true: end the run at the stop rule; false: record it and go on
        "benchmark": 0.8,
        "lambda": 1000.0,              # ada_feeding: context L2 regularisation
        "lambda_posthoc": 1.0,         # ada_feeding: post hoc damping (0 or 1 there)
        "alpha": 0.01,                 # ada_feeding: LinUCB exploration
        "epsilon": 0.1,                # ada_feeding: epsilon-greedy
        "feature_scale": 100.0,
        "template_map": {},            # test food -> training food, overrides the automatic mapping
    },
}
# Simulated test foods whose training-set folder has another name (stages.common.schema.normalise_food does the rest).
TRAINING_NAMES = {"mashed_potatoes": "mashedpotatoes", "donut_holes": "donutholes", "rice": "riceandbeans"}
TRIAL_COLUMNS = ["run", "round", "position", "food", "instance", "policy", "action", "success", "after_stop",
                 "context", "posthoc"]


def _training_name(food: str) -> str:
    return TRAINING_NAMES.get(food, normalise_food(food.replace("_", "")))


def template_map(foods: list[str], vis_mean: dict, templates: pd.DataFrame, overrides: dict) -> pd.DataFrame:
    """Which template each test food's classified_template policy uses, and why."""
    by_food = dict(zip(templates["source_trial_id"].astype(str), templates["action"]))
    rows, direct = {}, {}
    for f in foods:
        if f in overrides and str(overrides[f]) in by_food:
            rows[f] = (str(overrides[f]), "template_map parameter", "")
        elif _training_name(f) in by_food:
            rows[f] = direct[f] = (_training_name(f), "same food in the demonstrations", "")
    for f in foods:
        if f in rows:
            continue
        if direct:
            near = min(direct, key=lambda g: (float(np.linalg.norm(vis_mean[f] - vis_mean[g])), g))
            rows[f] = (direct[near][0], "nearest by visual context", near)
        elif len(by_food):
            first = sorted(by_food)[0]
            rows[f] = (first, "no test food in the demonstrations: first template", "")
    return pd.DataFrame([{"food": f, "training_food": t, "template": by_food[t], "rule": why, "via_food": via}
                         for f, (t, why, via) in sorted(rows.items())],
                        columns=["food", "training_food", "template", "rule", "via_food"])


def _prepare(tables, p):
    pool, vis = tables["online_pool"], tables["visual_contexts"]
    acts, tmpl = tables["actions"], tables["template_actions"]
    kinds = ("medoid", "baseline") if p["arms"] == "medoids+baselines" else ("medoid",)
    if p["arms"] not in ("medoids", "medoids+baselines"):
        raise ValueError(f"online.arms must be 'medoids' or 'medoids+baselines' (got {p['arms']!r})")
    arms = acts.loc[acts["kind"].isin(kinds), "action"].tolist()
    templates = tmpl["action"].tolist()
    everything = arms + [t for t in templates if t not in arms]
    foods = sorted(set(vis["food"]) & set(pool["food"]))
    excl = []
    cube, haptic, ctx, posthoc_raw, ctx_raw, instances = {}, {}, {}, {}, {}, {}
    hap = pool[contexts.HAPTIC_FEATURES].to_numpy(float)
    h_mu, h_sd = contexts.standardiser(hap[pool["action"].isin(arms).to_numpy()] if len(pool) else hap)
    v_all = vis[contexts.VISUAL_FEATURES].to_numpy(float)
    v_mu, v_sd = contexts.standardiser(v_all)
    scale = float(p["feature_scale"])
    kept = []
    for f in foods:
        vf = vis[vis["food"] == f].sort_values("trial")
        inst = vf["trial"].astype(int).tolist()
        pf = pool[pool["food"] == f]
        idx = {(a, int(t)): i for i, (a, t) in enumerate(zip(pf["action"], pf["trial"]))}
        missing = [(a, t) for a in everything for t in inst if (a, t) not in idx]
        if any(a in arms for a, _ in missing) or not inst:
            excl.append({"trial_id": f, "rule": "pool_incomplete", "file": "", "value": float(len(missing)),
                         "threshold": 0.0, "reason": f"{f}: no rollout for " + ", ".join(f"{a}#{t}" for a, t in
                                                                                         missing[:6])})
            continue
        kept.append(f)
        instances[f] = inst
        raw = vf[contexts.VISUAL_FEATURES].to_numpy(float)
        ctx_raw[f] = raw
        ctx[f] = scale * np.column_stack([np.ones(len(raw)), (raw - v_mu) / v_sd])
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
        cube[f], haptic[f], posthoc_raw[f] = s, h, hr
    vis_mean = {f: ((ctx_raw[f] - v_mu) / v_sd).mean(axis=0) for f in kept}
    tm = template_map(kept, vis_mean, tmpl, dict(p.get("template_map") or {}))
    return dict(arms=arms, templates=[t for t in templates if t in everything], everything=everything, foods=kept,
                cube=cube, haptic=haptic, ctx=ctx, ctx_raw=ctx_raw, posthoc_raw=posthoc_raw, instances=instances,
                template_map=tm), excl


def schedule(foods: list[str], instances: dict, rounds: int, seed: int) -> list[tuple[int, int, str, int]]:
    """(round, position, food, instance index) of every trial of a run: a fresh food order per round."""
    rng = np.random.default_rng(stable_seed(seed, "schedule"))
    out = []
    for r in range(rounds):
        for pos, fi in enumerate(rng.permutation(len(foods))):
            f = foods[fi]
            out.append((r + 1, pos, f, int(rng.integers(len(instances[f])))))
    return out


def play(policy: str, sched, data, p, seed: int):
    """Run one policy through a schedule. Returns per-trial (action index, success) and the final linear model."""
    rng = np.random.default_rng(stable_seed(seed, "policy", policy))
    every = data["everything"]
    arms = [every.index(a) for a in data["arms"]]
    tmpl = [every.index(a) for a in data["templates"]]
    if policy in ("random_template", "classified_template") and not tmpl:
        raise ValueError("template policies need template actions (template_actions is empty)")
    K = len(arms)
    d = next(iter(data["ctx"].values())).shape[1]
    model = contexts.LinearModel(K, d, len(contexts.HAPTIC_FEATURES), p["lambda"], p["lambda_posthoc"],
                                 use_posthoc=policy == "linucb_posthoc") if policy in LINEAR else None
    best = {f: arms[int(np.argmax(np.nanmean(data["cube"][f][arms], axis=1)))] for f in data["foods"]}
    cls = dict(zip(data["template_map"]["food"], data["template_map"]["template"]))
    eps = float(p["epsilon"])
    out = []
    for _, _, f, k in sched:
        x = data["ctx"][f][k]
        prob = 1.0
        if model is not None:
            j, prob = contexts.choose(policy, model, x, rng, float(p["alpha"]), eps)
        elif policy == "oracle":
            a = best[f]
        elif policy == "random_template":
            a = tmpl[int(rng.integers(len(tmpl)))]
        elif policy == "classified_template":
            a = every.index(cls[f])
        else:
            raise ValueError(f"unknown policy {policy!r} (known: {', '.join(POLICIES)})")
        if model is not None:
            a = arms[j]
        success = bool(data["cube"][f][a, k] == 1.0)
        if model is not None:
            model.update(j, x, 1.0 - float(success), data["haptic"][f][a, k], prob)
        out.append((a, success))
    return out, model


def run(tables, params):
    p = {**STAGE["params"], **(params or {})}
    data, excl = _prepare(tables, p)
    rounds = int(p["max_rounds"])
    trials, stops, weights = [], [], []
    if data["foods"] and data["arms"]:
        nf = len(data["foods"])
        names = ["bias"] + contexts.VISUAL_FEATURES
        for run_row in tables["online_runs"].sort_values("run").to_dict("records"):
            run_id, seed = int(run_row["run"]), int(run_row["seed"])
            sched = schedule(data["foods"], data["instances"], rounds, seed)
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
    out = {"online_trials": pd.DataFrame(trials, columns=TRIAL_COLUMNS),
           "online_stops": pd.DataFrame(stops, columns=["run", "policy", "rounds_played", "stop_round",
                                                        "first_benchmark_round", "round_success"]),
           "online_weights": pd.DataFrame(weights, columns=["run", "policy", "action", "feature", "weight"]),
           # the same for every run: emitted by the task of the first run only, so the table has it once
           "online_template_map": data["template_map"] if 0 in set(tables["online_runs"]["run"]) else
           data["template_map"].iloc[:0]}
    if excl and 0 in set(tables["online_runs"]["run"]):
        out["exclusions"] = pd.DataFrame(excl)
    return out
