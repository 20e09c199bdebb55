"""The clustering report: a self-contained page with the elbow, medoid paths, sizes and the food x action table."""
from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest

from stages import cluster, cluster_sweep, reference, report_library
from stages.common.schema import from_paper_csv
from conftest import run_stage

REF = reference.path("action_schema_data.csv").parent


@pytest.fixture(scope="module")
def tables():
    points = from_paper_csv(pd.read_csv(REF / "action_schema_data.csv"))
    elbow = run_stage(cluster_sweep, {"schema_points": points}, {"k_min": 8, "k_max": 14})["elbow"]
    return {"schema_points": points, "elbow": elbow, **run_stage(cluster, {"schema_points": points, "elbow": elbow}, {})}


def test_report_page(tables):
    out = run_stage(report_library, tables, {})
    assert set(out) == {"files"}
    html = out["files"][report_library.REPORT_PATH].decode()
    assert html.startswith("<!doctype html>")
    k = int(tables["elbow"].loc[tables["elbow"]["chosen"], "k"].item())
    assert f"Chosen k = {k} (elbow found by kneedle" in html
    assert len(re.findall(r'<img alt="[^"]*" src="data:image/png;base64,', html)) == 3
    for heading in ("Elbow", "Medoid fork paths (food frame)", "Cluster sizes", "Food x action counts"):
        assert f"<h2>{heading}</h2>" in html
    # The food x action table counts every clustered demonstration once.
    section = html.split("<h2>Food x action counts</h2>")[1]
    header = re.findall(r"<th>([^<]*)</th>", section.split("</thead>")[0])
    assert [c for c in header if c.startswith("A")] == [f"A{i}" for i in range(k)] and header[0] == "food" and header[-1] == "total"
    body = section.split("<tbody>")[1].split("</tbody>")[0]
    rows = [re.findall(r"<td>([^<]*)</td>", r) for r in body.split("</tr>") if "<td>" in r]
    assert len(rows) == tables["schema_points"]["Food"].nunique()
    assert sum(int(r[-1]) for r in rows) == len(tables["assignments"]) == 407
    assert all(sum(map(int, r[1:-1])) == int(r[-1]) for r in rows)


def test_report_without_medoids_does_not_raise(tables):
    empty = {**tables, "medoids": tables["medoids"].iloc[:0], "assignments": tables["assignments"].iloc[:0],
             "elbow": tables["elbow"].iloc[:0]}
    html = run_stage(report_library, empty, {})["files"][report_library.REPORT_PATH].decode()
    assert "No medoids" in html and "No sweep" in html


def test_no_elbow_is_said_in_words_and_never_circled_as_an_elbow(tables):
    elbow = tables["elbow"].copy()
    elbow["chosen"] = elbow["k"] == elbow["k"].min()
    elbow["chosen_by"] = elbow["chosen"].map({True: "fallback_k_min", False: ""})
    html = run_stage(report_library, {**tables, "elbow": elbow}, {})["files"][report_library.REPORT_PATH].decode()
    assert "<b>No elbow found</b>" in html and "elbow found by kneedle" not in html
    assert report_library.found_elbow(elbow[elbow["chosen"]]) is False
    assert report_library.found_elbow(tables["elbow"][tables["elbow"]["chosen"].astype(bool)]) is True
