"""Stage report_online: reports/online.html, the simulated Experiment 2 and SCONE's template baselines.

Per policy the round-1 success, the run's benchmark and near-optimum rounds and the final success, each with its
interval across the runs (independent replicates: each run its own bootstrap pool); the optimum with its arm chosen
on held-out instances; learning curves as small multiples (one panel per policy, its band across runs); SCONE's
classified template (the classifier's cross-validated accuracy and confusion matrices, and what its predictions
cost); how well the visual contexts separate the foods; per food the round it converged; Experiment 1's best action
per family (coverage in hindsight); the contexts and the learned weights; the paper's Experiment 2 side by side.
"""
from __future__ import annotations

import html

import numpy as np
import pandas as pd

from stages.common import contexts, report
from stages.common.report import plt

STAGE = {
    "name": "report_online",
    "inputs": ["online_rounds", "online_policies", "online_foods", "library_comparison", "online_template_map",
               "visual_contexts", "online_weights", "online_pool", "online_classifier", "classified_outcomes",
               "context_separability"],
    "outputs": [],
    "files": ["reports/online.html"],
    "params": {
        # The paper's Experiment 2 (Sec. 6.2, LinUCB with visual + post hoc context on the robot, one run, n = 14)
        "paper": {"round1": 0.5, "benchmark_round": 8, "near_optimum_round": 13, "optimum": 0.946,
                  "food_convergence_rounds": 5, "slowest_foods": ["jello", "rice", "noodles", "mashed_potatoes"]},
        "main_policy": "linucb_posthoc",  # the policy set beside the paper's Experiment 2; its learned model is drawn
    },
    "shared": ["benchmark", "near_optimum"],   # drawn and named as online_summary counted them
}
COLOURS = {"linucb": "tab:blue", "linucb_posthoc": "tab:purple", "epsilon_greedy": "tab:green", "random": "tab:gray",
           "oracle": "black", "random_template": "tab:orange", "classified_template": "tab:brown"}


def _curves(rounds: pd.DataFrame, policies: pd.DataFrame, bench: float) -> bytes:
    """Small multiples: one panel per policy with its band across runs, the optimum's band and the benchmark; a
    last panel with every mean curve, no bands."""
    pols = list(policies["policy"])
    n = len(pols) + 1
    cols = 4 if n > 4 else n
    rows_ = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(3.4 * cols, 2.8 * rows_), sharex=True, sharey=True,
                             squeeze=False)
    p0 = policies.iloc[0]
    opt, lo, hi = float(p0["optimum"]), float(p0["optimum_low"]), float(p0["optimum_high"])
    for ax, pol in zip(axes.flat, pols):
        r = rounds[rounds["policy"] == pol].sort_values("round")
        c = COLOURS.get(pol, "tab:blue")
        if np.isfinite(opt):
            ax.axhspan(lo, hi, color="k", alpha=0.08, lw=0)
            ax.axhline(opt, color="k", ls=":", lw=1)
        ax.axhline(bench, color="r", ls="--", lw=1)
        ax.fill_between(r["round"], r["low"], r["high"], color=c, alpha=0.25, lw=0)
        ax.plot(r["round"], r["rate"], "o-", ms=3, color=c)
        ax.set_title(pol, fontsize=10)
        ax.set_ylim(0, 1.02)
    last = axes.flat[len(pols)]
    for pol in pols:
        r = rounds[rounds["policy"] == pol].sort_values("round")
        last.plot(r["round"], r["rate"], "-", lw=1.5, color=COLOURS.get(pol), label=pol)
    last.axhline(bench, color="r", ls="--", lw=1)
    last.set_title("all policies: means", fontsize=10)
    last.legend(fontsize=6, loc="lower right")
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("success per round")
    for ax in axes[-1, :]:
        ax.set_xlabel("round")
    runs = int(rounds["runs"].max())
    fig.suptitle(f"Mean over {runs} runs; band: 2.5-97.5th percentile across runs (n = {runs}: each run its own "
                 f"bootstrap pool, food order and policy draws); grey: optimum (held-out oracle) and its band; red: "
                 f"benchmark {bench:.0%}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return report.figure_png(fig)


def _confusion(conf: pd.DataFrame, split: str, title: str) -> bytes | None:
    c = conf[conf["split"] == split]
    if not len(c):
        return None
    m = c.pivot_table(index="true", columns="predicted", values="count", aggfunc="sum", fill_value=0)
    share = m.div(m.sum(axis=1), axis=0)
    fig, ax = plt.subplots(figsize=(1.6 + 0.38 * m.shape[1], 1.4 + 0.26 * m.shape[0]))
    ax.imshow(share.values, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if m.values[i, j]:
                ax.text(j, i, str(int(m.values[i, j])), ha="center", va="center", fontsize=7,
                        color="white" if share.values[i, j] > 0.6 else "black")
    ax.set_xticks(range(m.shape[1]), m.columns, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(m.shape[0]), m.index, fontsize=8)
    ax.set_xlabel("predicted training food")
    ax.set_ylabel("true food")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return report.figure_png(fig)


def _families(cmp: pd.DataFrame, bench: float) -> bytes:
    per = cmp[(cmp["food"] != "(all)") & cmp["family"].isin(["baselines", "medoids", "templates"])]
    foods = sorted(per["food"].unique())
    fams = [f for f in ("medoids", "templates", "baselines") if f in set(per["family"])]
    fig, ax = plt.subplots(figsize=(max(7, 0.75 * len(foods)), 3.8))
    x = np.arange(len(foods))
    w = 0.8 / max(len(fams), 1)
    for i, (fam, col) in enumerate(zip(fams, ("tab:blue", "tab:orange", "tab:gray"))):
        s = per[per["family"] == fam].set_index("food").reindex(foods)
        rate = s["rate"].to_numpy(float)
        err = np.clip(np.nan_to_num(np.vstack([rate - s["wilson_low"], s["wilson_high"] - rate])), 0, None)
        ax.bar(x + (i - (len(fams) - 1) / 2) * w, rate, w, yerr=err, capsize=2, color=col, label=f"best of {fam}")
    ax.axhline(bench, color="r", ls="--", lw=1)
    ax.set_xticks(x, foods, rotation=45, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("best action's success (Wilson 95%)")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title("Experiment 1: best action per food, by family")
    return report.figure_png(fig)


def _weights(w: pd.DataFrame, policy: str) -> bytes | None:
    sub = w[w["policy"] == policy]
    if not len(sub):
        return None
    m = sub.groupby(["action", "feature"], sort=False)["weight"].mean().unstack()
    m = m.reindex(columns=list(dict.fromkeys(sub["feature"])))
    fig, ax = plt.subplots(figsize=(1.5 + 0.7 * m.shape[1], 1 + 0.35 * m.shape[0]))
    lim = float(np.nanmax(np.abs(m.values))) or 1.0
    im = ax.imshow(m.values, cmap="coolwarm", vmin=-lim, vmax=lim, aspect="auto")
    ax.set_xticks(range(m.shape[1]), m.columns, rotation=45, ha="right")
    ax.set_yticks(range(m.shape[0]), m.index)
    fig.colorbar(im, ax=ax, label="weight on predicted loss (mean over runs)")
    ax.set_title(f"{policy}: learned loss model, action x feature")
    return report.figure_png(fig)


def _fmt_round(v) -> str:
    return "never" if v is None or not np.isfinite(v) or v <= 0 else f"{v:g}"


def _pct(v) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.0%}"


def _iv(r, key: str, pct: bool = True) -> str:
    f = _pct if pct else _fmt_round
    mid = r[f"{key}_rate"] if f"{key}_rate" in r else r[key]
    return f"{f(mid)} [{f(r[f'{key}_low'])}, {f(r[f'{key}_high'])}]"


def _paper_table(pol: pd.DataFrame, foods: pd.DataFrame, prm: dict, main: str) -> pd.DataFrame:
    paper = prm["paper"]
    m = pol.set_index("policy")
    if main not in m.index:
        main = m.index[0]
    r = m.loc[main]
    rows = [{"claim": "success in round 1", "paper": f"about {paper['round1']:.0%}", "here": _iv(r, "first_round")},
            {"claim": f"round the {float(prm['benchmark']):.0%} benchmark is reached", "paper": f"by round {paper['benchmark_round']}",
             "here": f"median run {_iv(r, 'benchmark_round', False)} ({_pct(r['runs_reaching_benchmark'])} of runs); "
                     f"mean curve: {_fmt_round(r['mean_curve_benchmark_round'])}"},
            {"claim": "the optimum (best medoid per food)", "paper": f"{paper['optimum']:.1%} (Experiment 1)",
             "here": f"{r['optimum']:.1%} [{r['optimum_low']:.1%}, {r['optimum_high']:.1%}] (arm chosen on held-out "
                     f"instances); in-sample {r['in_sample_optimum']:.1%}"},
            {"claim": f"near the optimum (first round at {prm['near_optimum']:.0%} of it)",
             "paper": f"by round {paper['near_optimum_round']}",
             "here": f"median run {_iv(r, 'near_optimum_round', False)}"},
            {"claim": "final success", "paper": "above 90% in the last round (the stop rule)",
             "here": f"round {int(r['rounds'])}: {_iv(r, 'final')}"}]
    f = foods[(foods["policy"] == main) & foods["learnable"]]
    if len(f):
        within = int(((f["convergence_round"] <= paper["food_convergence_rounds"])
                      & (f["converged_share"] >= 0.5)).sum())
        slow = f.assign(cr=f["convergence_round"].fillna(np.inf)).sort_values(["cr", "converged_share"],
                                                                             ascending=[False, True])
        rows.append({"claim": f"foods converging within {paper['food_convergence_rounds']} rounds", "paper": "most",
                     "here": f"{within} of {len(f)} foods some medoid succeeds on (median run)"})
        rows.append({"claim": "slowest foods", "paper": ", ".join(paper["slowest_foods"]),
                     "here": ", ".join(slow["food"].head(4))})
    return pd.DataFrame(rows).rename(columns={"here": f"here: {main}"})


def _paper_tables(pol: pd.DataFrame, foods: pd.DataFrame, prm: dict, main: str) -> pd.DataFrame:
    """The paper's claims with this run's figures for the main policy and for LinUCB on visual context alone."""
    out = _paper_table(pol, foods, prm, main)
    for other in ("linucb",):
        if other != main and other in set(pol["policy"]):
            out[f"here: {other}"] = _paper_table(pol, foods, prm, other).iloc[:, -1].to_numpy()
    return out


def _views(vis: pd.DataFrame) -> str:
    cells = []
    for _, r in vis[vis["view_png"].map(len) > 0].sort_values("food").iterrows():
        cells.append(f'<figure style="display:inline-block;margin:4px;text-align:center">'
                     f'{report.img_tag(bytes(r["view_png"]), r["food"])}<figcaption>{html.escape(r["food"])}'
                     f'</figcaption></figure>')
    return "".join(cells)


def _intro(pol, foods, vis, pool, params, main) -> tuple[str, str]:
    bench = float(params["benchmark"])
    src = sorted(set(pool["haptic_source"])) if len(pool) else []
    runs = int(pol["runs"].max())
    n_inst = int(vis.groupby("food")["trial"].nunique().min()) if len(vis) else 0
    ok = f"{pool.loc[pool['kind'] == 'medoid', 'posthoc_ok'].mean():.0%}" if "posthoc_ok" in pool else "n/a"
    intro = (f"<p>{runs} runs of {int(pol['rounds'].max())} rounds, one trial of each of {foods['food'].nunique()} "
             f"foods per round, replayed from the Experiment 1 pool ({n_inst} food instances per food, every action "
             f"simulated on each). <b>Replicates:</b> each run replays its own bootstrap resample of every food's "
             f"instances, with its own food order and policy draws. <b>Intervals</b> are the 2.5th-97.5th "
             f"percentiles of the runs' values (n = {runs} runs): the spread of one run's figure, which is what the "
             f"paper's single run shows; they also hold the pool's sampling error, since every run resamples it. "
             f"<b>Optimum</b>: the oracle, whose arm for a trial is the food's best on its other instances (never the "
             f"one it is scored on); the in-sample optimum (best arm chosen and scored on the same pool) is "
             f"optimistic. Arms: the library's medoids. Haptic post hoc context from: {', '.join(src) or 'none'}, "
             f"cropped as ada_feeding crops HapticNet's input; the crop succeeded on {ok} of medoid rollouts, and "
             f"the post hoc policy is not updated on the others (ada_feeding's \"Bad Posthoc\").</p>")
    m = pol.set_index("policy")
    if {"linucb", "linucb_posthoc"} <= set(m.index) and "vs_linucb" in m.columns:
        r = m.loc["linucb_posthoc"]
        verdict = ("helps" if r["vs_linucb_low"] > 0 else "hurts" if r["vs_linucb_high"] < 0 else
                   "does not help" if r["vs_linucb"] <= 0 else "may help (one run's difference can be either sign)")
        intro += (f"<p><b>Post hoc context {verdict} here</b> (this pool): over all rounds linucb_posthoc succeeds "
                  f"{100 * r['vs_linucb']:+.1f} points against linucb in the same runs "
                  f"[{100 * r['vs_linucb_low']:+.1f}, {100 * r['vs_linucb_high']:+.1f}] (n = {runs} runs), lower "
                  f"in {_pct(r['worse_than_linucb'])} of them.</p>")
    opt = float(pol["optimum"].iloc[0])
    above = [p for p in m.index if p != "oracle" and m.loc[p, "final_rate"] > opt]
    if above:
        intro += (f"<p>{', '.join(above)} end above the held-out optimum: a learner replaying the pool learns the "
                  f"pool's own best arms, while the held-out oracle chooses on {n_inst - 1} instances per food and can "
                  f"miss them. With few instances the held-out optimum is pessimistic and the in-sample one "
                  f"({float(pol['in_sample_optimum'].iloc[0]):.0%}) optimistic; more instances "
                  f"(<code>--set rollouts.trials=10</code>) narrow the gap.</p>")
    best = float(pol["in_sample_optimum"].iloc[0])
    if np.isfinite(best) and best < bench:
        intro += (f"<p><b>Even the in-sample optimum here, the best any policy can do on this pool, is {best:.0%}, "
                  f"below the {bench:.0%} benchmark: no policy's mean curve can reach the benchmark on this library "
                  f"and simulator.</b></p>")
    return ("Compared with the paper (Experiment 2)", intro + report.table_html(_paper_tables(pol, foods, params, main)))


def _policies(pol, params) -> tuple[str, str]:
    runs = int(pol["runs"].max())
    ptab = pd.DataFrame({
        "policy": pol["policy"],
        "round 1": [_iv(r, "first_round") for _, r in pol.iterrows()],
        "benchmark round (runs reaching)": [f"{_iv(r, 'benchmark_round', False)} ({_pct(r['runs_reaching_benchmark'])})"
                                            for _, r in pol.iterrows()],
        "near-optimum round (runs reaching)": [f"{_iv(r, 'near_optimum_round', False)} "
                                               f"({_pct(r['runs_near_optimum'])})" for _, r in pol.iterrows()],
        "final round": [_iv(r, "final") for _, r in pol.iterrows()],
        "all rounds": [_iv(r, "overall") for _, r in pol.iterrows()],
        "stop rule (runs)": [f"{_fmt_round(a)} ({_pct(b)})" for a, b in zip(pol["stop_round"], pol["runs_stopping"])]})
    r0 = pol.iloc[0]
    return ("Policies: each figure with its interval across runs",
            f"<p>Each cell: mean (success) or median (round) over the {runs} runs, [2.5th, 97.5th percentile] across "
            f"them (n = {runs} runs; what varies: the run's bootstrap pool, food order, instances drawn, policy "
            f"draws). Rounds are each run's first round at the benchmark ({float(params['benchmark']):.0%}) or at "
            f"{float(params['near_optimum']):.0%} of the optimum; \"never\": not within the rounds played; in "
            f"brackets the share of runs that got there. Optimum (held-out oracle): <b>{r0['optimum']:.1%} "
            f"[{r0['optimum_low']:.1%}, {r0['optimum_high']:.1%}]</b>; in-sample optimum "
            f"{r0['in_sample_optimum']:.1%}. Stop rule: a round above 90%.</p>" + report.table_html(ptab))


def _convergence(pol, foods) -> tuple[str, str]:
    """Per food and policy: the round from which every later choice is good enough."""
    conv = foods.pivot(index="food", columns="policy", values="convergence_round")
    share = foods.pivot(index="food", columns="policy", values="converged_share")
    order = [p for p in pol["policy"] if p in conv.columns]
    tab = conv[order].map(_fmt_round) + " (" + share[order].map(lambda v: f"{v:.0%}") + ")"
    learnable = foods.groupby("food")["learnable"].first()
    tab[~learnable.reindex(tab.index).to_numpy()] = "n/a"
    tab = tab.reset_index()
    tab.columns.name = None
    return ("Per food: the round it converged",
            "<p>Median over runs of the first round from which every later choice for the food is a "
            "sufficiently good action (pool success at least min(benchmark, the food's best medoid)); in "
            "brackets the share of runs that converged within the rounds played; n/a: no medoid ever "
            "succeeds on the food.</p>"
            + report.table_html(tab))


def _families_section(cmp, bench, pol) -> tuple[str, str]:
    allrows = cmp[cmp["food"] == "(all)"][["family", "actions", "foods_covered", "foods", "n", "successes", "rate",
                                            "wilson_low", "wilson_high"]]
    m = pol.set_index("policy")
    base = "".join(f"<li>{p}: all rounds {_iv(m.loc[p], 'overall')}, final round {_iv(m.loc[p], 'final')}</li>"
                   for p in ("random_template", "classified_template", "linucb", "oracle") if p in m.index)
    return ("Experiment 1 by family: coverage in hindsight, not SCONE's baselines",
            "<p>Per food the family's best action, chosen on the same trials it is scored on (Wilson 95%, n = that "
            "action's rollouts on the food); '(all)' pools the best-per-food trials (the paper's 94.6% row) and "
            "counts the foods whose best action reaches the benchmark. Templates are SCONE's (the mean of each "
            "training food's schema points). The templates' row measures how well the template library "
            "<i>covers</i> the foods when the right template is known in hindsight, as the medoids' row does for the "
            "medoids: neither is a policy, and a difference between them is a difference in coverage. SCONE's two "
            "template baselines are policies, and their own outcomes in the online runs are:</p><ul>" + base
            + "</ul>" + report.table_html(allrows) + report.img_tag(_families(cmp, bench), "families"))


def _classifier_section(conf, outcomes, tm) -> list[tuple[str, str]]:
    cv = conf[conf["split"] == "cv"]
    n = int(cv["count"].sum())
    acc = float(cv.loc[cv["true"] == cv["predicted"], "count"].sum() / n) if n else np.nan
    classes = sorted(set(cv["true"]) | set(conf.loc[conf["split"] == "test", "predicted"]))
    twins = tm[tm["training_food"] != ""]
    test_acc = float(twins["correct"].mean()) if len(twins) else np.nan
    text = (f"<p>SCONE's Classified Template: a classifier trained on the training foods' observations picks the "
            f"template of the training food it predicts, and it can be wrong (SCONE's sago). Here: a logistic "
            f"regression on the visual features (standardised), trained on the renders of the {len(classes)} "
            f"demonstration foods that the simulator also models ({', '.join(classes)}), at seeds that are no pool "
            f"instance's. <b>Cross-validated accuracy on the training renders: {_pct(acc)}</b> (n = {n} renders, "
            f"stratified folds). On the pool instances of the test foods that are training foods: {_pct(test_acc)} "
            f"(n = {len(twins)}). The other test foods have no training food of their own, so any prediction is a "
            f"wrong category, as sago was in SCONE; the demonstration foods the simulator does not model (no render, "
            f"so no training data) can never be predicted. Only the visual context is used: SCONE's interaction "
            f"trace comes from a probing step the online experiment does not have.</p>")
    out = [("Classified template: the classifier", text)]
    for split, title in (("cv", "cross-validated, training renders"), ("test", "test foods' pool instances")):
        png = _confusion(conf, split, f"confusion matrix: {title} (counts)")
        if png:
            out[-1] = (out[-1][0], out[-1][1] + report.img_tag(png, f"confusion {split}"))
    if len(outcomes):
        out.append(("Classified template: what its predictions cost",
                    "<p>Per test food: its own training food (blank: none), the share of its instances classified "
                    "as it, the training food predicted most, and the classified template's success over the "
                    "online trials, split by right and wrong predictions; own_template_rate: the pool success of "
                    "the food's own template.</p>" + report.table_html(outcomes)))
    return out


def _separability(sep) -> tuple[str, str]:
    return ("How well the visual context separates the foods",
            "<p>Cross-validated accuracy of the food (logistic regression on standardised features, stratified "
            "folds) over every food's pool instances and training renders, per feature set. The simulator renders "
            "each food in one colour, so colour alone separates them: what the linear learner needs besides is a "
            "context in which the foods share a positive part (here: CIELAB histograms, texture and depth profile "
            "scaled to [0, 1]) rather than z-scores, which make different foods' contexts nearly orthogonal.</p>"
            + report.table_html(sep))


def _contexts(vis, pool) -> list[tuple[str, str]]:
    vtab = vis.groupby("food")[contexts.BASIC_VISUAL + ["lab_l", "lab_a", "lab_b", "grad_mean", "edge_density",
                                                       "height_p50_mm"]].mean().reset_index()
    out = [("Visual context (top-down RGB-D, rendered before acting)",
            _views(vis) + "<p>Mean over the food's instances (a few of the features):</p>" + report.table_html(vtab))]
    if len(pool):
        med = pool[pool["kind"] == "medoid"]
        extra = {"posthoc_ok": ("posthoc_ok", "mean")} if "posthoc_ok" in med else {}
        htab = med.groupby("food").agg(contact=("contact", "mean"), **extra,
                                       **{c: (c, "mean") for c in contexts.HAPTIC_FEATURES}).reset_index()
        out.append(("Haptic post hoc context (F/T after contact, medoid actions)",
                    "<p>Mean over every medoid rollout of the food; contact: share whose trace passed |fz| > 0.5 N; "
                    "posthoc_ok: share whose ada_feeding crop succeeded (the others are refused).</p>"
                    + report.table_html(htab)))
    return out


def run(tables, params):
    bench = float(params["benchmark"])
    rounds, pol, foods = tables["online_rounds"], tables["online_policies"], tables["online_foods"]
    cmp, tm, vis = tables["library_comparison"], tables["online_template_map"], tables["visual_contexts"]
    w, pool = tables["online_weights"], tables["online_pool"]
    main = str(params["main_policy"])
    if not len(rounds):
        sections = [("No online runs", "<p>The online experiment produced no trials (see the exclusions).</p>")]
        return {"files": {"reports/online.html": report.page("acqlib: online action selection", sections, params)}}
    sections = [_intro(pol, foods, vis, pool, params, main),
                _policies(pol, params),
                ("Learning curves", report.img_tag(_curves(rounds, pol, bench), "learning curves")),
                *_classifier_section(tables["online_classifier"], tables["classified_outcomes"], tm),
                _separability(tables["context_separability"]),
                _convergence(pol, foods),
                _families_section(cmp, bench, pol),
                *_contexts(vis, pool)]
    for policy in (main, "linucb"):
        png = _weights(w, policy)
        if png:
            sections.append((f"Learned linear model: {policy}", report.img_tag(png, policy)))
    return {"files": {"reports/online.html": report.page("acqlib: online action selection (Experiment 2)", sections, params)}}
