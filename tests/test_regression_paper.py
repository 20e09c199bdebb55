"""Regression against the paper's published clustering (stages/reference/corl23)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from stages import cluster, cluster_sweep, reference
from stages.common.schema import CLUSTER_FEATURES, SCHEMA_COLUMNS, from_paper_csv
from conftest import run_stage

REF = reference.path("action_schema_data.csv").parent
PAPER_ROWS = [38, 42, 191, 204, 233, 261, 270, 288, 299, 304, 332]


@pytest.fixture(scope="module")
def points():
    return from_paper_csv(pd.read_csv(REF / "action_schema_data.csv"))


@pytest.fixture(scope="module")
def swept(points):
    t0 = time.perf_counter()
    out = run_stage(cluster_sweep, {"schema_points": points}, {})
    return out, time.perf_counter() - t0


def test_elbow_is_k11_with_paper_inertia(swept):
    out, seconds = swept
    elbow = out["elbow"]
    assert list(elbow["k"]) == list(range(4, 61))
    assert (elbow["method"] == "alternate").all()
    assert elbow["chosen"].sum() == 1
    chosen = elbow[elbow["chosen"]].iloc[0]
    assert int(chosen["k"]) == 11 and chosen["chosen_by"] == "kneedle"
    by_k = elbow.set_index("k")["inertia"]
    assert by_k[4] == pytest.approx(1758.3, abs=0.05)
    assert by_k[11] == pytest.approx(1530.1, abs=0.05)
    assert out["exclusions"].empty  # the paper CSV has no NaN/inf rows
    print(f"sweep k=4..60 on {407} points: {seconds:.2f} s")
    assert seconds < 30  # measured ~0.2 s; generous for a loaded 2-core machine


def test_medoids_are_the_papers(points, swept):
    out = run_stage(cluster, {"schema_points": points, "elbow": swept[0]["elbow"]}, {})
    med = out["medoids"]
    assert list(med["source_row"]) == PAPER_ROWS  # action ids follow the row order
    assert list(med["action_id"]) == list(range(11))
    assert list(med["source_trial_id"]) == list(points["trial_id"].iloc[PAPER_ROWS])
    # Values in original units: the medoid rows themselves.
    np.testing.assert_array_equal(med[SCHEMA_COLUMNS].to_numpy(float),
                                  points.loc[PAPER_ROWS, SCHEMA_COLUMNS].to_numpy(float))

    ref = pd.read_csv(REF / "kmedoids_centers_k_11.csv", index_col=0)[CLUSTER_FEATURES].to_numpy(float)
    ours = med[CLUSTER_FEATURES].to_numpy(float)
    # Match as a set (cluster numbering differs): each paper medoid has exactly one of ours within round-off.
    close = np.all(np.isclose(ref[:, None, :], ours[None, :, :], rtol=1e-9, atol=1e-12), axis=2)
    assert (close.sum(axis=1) == 1).all() and (close.sum(axis=0) == 1).all()

    a = out["assignments"]
    assert len(a) == 407 and a["trial_id"].is_unique
    assert med["size"].sum() == 407
    assert med["total_inertia"].iloc[0] == pytest.approx(1530.0878, abs=1e-3)
    assert a["distance"].sum() == pytest.approx(med["inertia"].sum())
    # Every member is nearest to its own medoid and medoids are their own members at distance 0.
    assert np.allclose(a.set_index("trial_id").loc[med["source_trial_id"], "distance"], 0)


def test_pam_finds_lower_inertia(points, swept):
    elbow = swept[0]["elbow"]
    alt = run_stage(cluster, {"schema_points": points, "elbow": elbow}, {"k": 11})["medoids"]
    pam = run_stage(cluster, {"schema_points": points, "elbow": elbow}, {"k": 11, "kmedoids_method": "pam"})["medoids"]
    alt_i, pam_i = alt["total_inertia"].iloc[0], pam["total_inertia"].iloc[0]
    print(f"k=11 inertia: alternate {alt_i:.2f}, pam {pam_i:.2f}")
    assert pam_i < alt_i
    assert 1430 < pam_i < 1450  # the doc's 1437-1444 range, by init
    assert (pam["method"] == "pam").all()


def test_compare_pam_keeps_alternate_choice(points):
    elbow = run_stage(cluster_sweep, {"schema_points": points}, {"k_min": 9, "k_max": 13, "compare_pam": True})["elbow"]
    assert sorted(elbow["method"].unique()) == ["alternate", "pam"]
    assert elbow["chosen"].sum() == 1
    assert elbow.loc[elbow["chosen"], "method"].item() == "alternate"
    inertia = elbow.pivot(index="k", columns="method", values="inertia")
    assert (inertia["pam"] <= inertia["alternate"] + 1e-9).all()


def test_deterministic_and_bad_rows_excluded(points):
    bad = points.copy()
    bad.loc[5, CLUSTER_FEATURES[3]] = np.nan
    bad.loc[7, "Grasp_Duration"] = np.inf
    p = {"k_min": 4, "k_max": 12}
    a = run_stage(cluster_sweep, {"schema_points": bad}, p)
    b = run_stage(cluster_sweep, {"schema_points": bad}, p)
    pd.testing.assert_frame_equal(a["elbow"], b["elbow"])
    ex = a["exclusions"]
    assert list(ex["trial_id"]) == list(points["trial_id"].iloc[[5, 7]])
    assert (ex["rule"] == "non_finite_features").all()
    assert ex["value"].iloc[1] == "Grasp_Duration"
    c1 = run_stage(cluster, {"schema_points": bad, "elbow": a["elbow"]}, {})
    c2 = run_stage(cluster, {"schema_points": bad, "elbow": a["elbow"]}, {})
    pd.testing.assert_frame_equal(c1["medoids"], c2["medoids"])
    assert len(c1["assignments"]) == 405
    assert not set(ex["trial_id"]) & set(c1["assignments"]["trial_id"])


def test_tiny_input_is_an_error_naming_the_count(points):
    """Too few points for the sweep give no library worth the name: an error, never an empty elbow that a
    baselines-only library would be built from."""
    from pipeline.stage import StageError
    with pytest.raises(StageError, match="needs at least 5 clusterable schema points; there are 3"):
        run_stage(cluster_sweep, {"schema_points": points.iloc[:3]}, {})
    with pytest.raises(StageError, match="k = 4 needs more than 4 clusterable schema points; there are 3"):
        run_stage(cluster, {"schema_points": points.iloc[:3], "elbow": points.iloc[:0]}, {"k": 4})
