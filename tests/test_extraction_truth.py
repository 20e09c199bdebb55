"""Extraction against the synthetic ground truth, over the whole seeded small dataset (30 trials, seed 0).

The truth (stages/common/synth/truth.py) is the documented rules applied to the noise-free recording and its noise-free
depth image; the pipeline sees 1 mm / 0.5 deg pose noise and the rendered, noisy depth image. So the tolerances below
are those of the rules under noise, stated per test; `test_extraction_units.py` shows separately that the vectorised
rules reproduce a per-sample transcription of the reference script exactly on the same input.

The stages run through the runner when the lead's graph registers them; until then ingest runs through the runner
and the per-trial stages are called here with the runner's slicing rule (each trial's rows of every table that has a
trial_id column, other tables whole).
"""
from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from stages.common import frames, schema

SAMPLE = 1 / 50.0
@pytest.fixture(scope="module")
def extracted(synth_raw, tmp_path_factory):
    from pipeline import catalog
    from pipeline.runner import RunConfig, Runner
    base = tmp_path_factory.mktemp("extraction")
    data = base / "data"
    cfg = RunConfig(data=data, raw=synth_raw, reports=base / "reports", manifests=base / "manifests", workers=1)
    Runner(cfg, log=lambda *a: None).run(["schema_points"])
    tables = {n: catalog.load(n, root=data) for n in ("trials", "poses", "static_transforms", "camera", "surfaces",
                                                      "smoothed_poses", "segments", "accepted", "schema_points",
                                                      "exclusions")}
    gt = synth_raw / "ground_truth"
    tables["gt_segments"] = pd.read_csv(gt / "segments.csv")
    tables["gt_points"] = pd.read_csv(gt / "schema_points.csv")
    tables["gt_trials"] = pd.read_csv(gt / "trials.csv")
    yield tables
    shutil.rmtree(base, ignore_errors=True)


def _sample_errors(extracted) -> pd.DataFrame:
    seg = extracted["segments"].merge(extracted["gt_segments"], on="trial_id", suffixes=("", "_gt"))
    assert len(seg) == len(extracted["gt_segments"])  # every synthetic trial is segmented
    return pd.DataFrame({k: ((seg[k] - seg[f"{k}_gt"]) / SAMPLE).round().astype(int)
                         for k in ("start", "contact", "extraction", "end")}).set_index(seg["trial_id"])


def test_extraction_and_end_within_two_samples(extracted):
    """Tolerance: every trial within 2 samples (0.04 s): both depend only on the height, where noise is 1 mm."""
    err = _sample_errors(extracted)
    assert err["extraction"].abs().max() <= 2, err["extraction"]
    assert err["end"].abs().max() <= 2, err["end"]


def test_contact_within_a_few_samples(extracted):
    """Tolerance: median within 1 sample, at least 90% of trials within 1 and 95% within 3 samples (0.06 s).

    Contact is the first sample whose median-filtered distance to the *initial depth image* is <= 0, so millimetre
    depth noise decides it where the fork enters thin food slowly (fries, pizza). On the paper-sized dataset
    (524 trials) 95% are within 1 sample, 99% within 3.
    """
    e = _sample_errors(extracted)["contact"].abs()
    assert e.median() <= 1 and (e <= 1).mean() >= 0.90 and (e <= 3).mean() >= 0.95, e.describe()


def test_start_within_a_few_samples(extracted):
    """Tolerance: median within 1 sample, at least 80% of trials within 2 and 90% within 5 samples (0.1 s).

    The start is the end of the qualifying hover window with the highest point, the latest on a tie: pose noise moves
    that peak along the hover, and a window whose spread is just under the 5 cm threshold in the truth can be just over
    it with noise (then a start about 1 s earlier wins: 9 of 524 trials on the paper-sized dataset, 89% within 2).
    """
    e = _sample_errors(extracted)["start"].abs()
    assert e.median() <= 1 and (e <= 2).mean() >= 0.80 and (e <= 5).mean() >= 0.90, e.describe()


def test_long_dropouts_are_exactly_the_tracking_exclusions(extracted):
    """Every trial whose truth has a gap >= 0.5 s inside the action is excluded by a tracking rule, and no other."""
    gt = extracted["gt_trials"]
    assert gt["has_long_dropout"].any() and (~gt["has_long_dropout"]).any()
    want = set(gt.loc[gt["has_long_dropout"], "trial_id"])
    exc = extracted["exclusions"]
    got = set(exc.loc[exc["rule"].isin(["tracking_gap", "tracking_rate"]), "trial_id"])
    assert got == want
    assert want.isdisjoint(extracted["schema_points"]["trial_id"])
    # every trial is accounted for: a schema point or an exclusion row
    assert set(extracted["schema_points"]["trial_id"]) | set(exc["trial_id"]) == set(gt["trial_id"])


def _matched(extracted):
    sp = extracted["schema_points"].set_index("trial_id")
    g = extracted["gt_points"].set_index("trial_id").loc[sp.index]
    err = _sample_errors(extracted).loc[sp.index]
    return sp, g, err


def test_schema_point_columns_and_keys(extracted):
    sp = extracted["schema_points"]
    assert list(sp.columns) == ["trial_id"] + schema.PAPER_COLUMNS
    assert np.isfinite(sp[schema.SCHEMA_COLUMNS].to_numpy(dtype=float)).all()
    assert set(sp["Food"]) <= {schema.normalise_food(f) for f in extracted["gt_trials"]["food"]}
    assert "chicken" not in set(sp["Food"]) and "mashedpotato" not in set(sp["Food"])
    assert (sp["Save Timestamp"] == sp["Trial_Start_Time"]).all()
    gt = extracted["gt_points"].set_index("trial_id").loc[sp["trial_id"]]
    np.testing.assert_allclose(sp["Trial_Start_Time"], gt["Trial_Start_Time"], atol=1e-6)
    np.testing.assert_allclose(sp["Trial_Duration"], gt["Trial_Duration"], atol=1e-6)


def test_geometry_within_bounds_where_the_times_agree(extracted):
    """On trials whose contact, extraction and end are within 1 sample of the truth (at least 2/3 of them):
    target offset within 5 mm per axis, initial translation within 1 cm, initial orientation within 8 deg,
    grasp and extraction durations within 2 samples (0.045 s with jitter), the twists' linear parts within 3 cm/s
    (grasp) / 10 cm/s (extraction: a 0.1-0.3 s phase divides the 1 mm noise by its duration). The food frame comes from the image
    (segment_food), so these bounds include its error (about 1 mm, 2 deg)."""
    sp, g, err = _matched(extracted)
    ok = (err[["contact", "extraction", "end"]].abs() <= 1).all(axis=1)
    assert ok.mean() >= 2 / 3
    s, t = sp[ok], g[ok]
    assert (s[schema.TARGET_OFFSET] - t[schema.TARGET_OFFSET]).abs().to_numpy().max() < 0.005
    assert (s[schema.INITIAL_TRANSLATION] - t[schema.INITIAL_TRANSLATION]).abs().to_numpy().max() < 0.01
    rel = frames.from_xyz_euler(s[schema.INITIAL_ROTATION].to_numpy()).inv() * frames.from_xyz_euler(
        t[schema.INITIAL_ROTATION].to_numpy())
    assert np.degrees(rel.magnitude()).max() < 8
    for c in ("Grasp_Duration", "Extraction_Duration"):
        assert (s[c] - t[c]).abs().max() <= 2.25 * SAMPLE  # 2 samples, with the recording jitter
    assert (s[schema.GRASP_LINEAR] - t[schema.GRASP_LINEAR]).abs().to_numpy().max() < 0.03
    assert (s[schema.EXTRACTION_LINEAR] - t[schema.EXTRACTION_LINEAR]).abs().to_numpy().max() < 0.10


def test_force_thresholds_within_five_percent(extracted):
    """Force and torque thresholds within 5% of the truth wherever the phase boundaries are the truth's samples
    (the window maxima are exact functions of the boundaries; the F/T signal rises steeply at contact, so a boundary
    one sample off can move the pre-grasp maximum by half)."""
    sp, g, err = _matched(extracted)
    pre = (err["start"] == 0) & (err["contact"] == 0)
    grasp = (err["contact"] == 0) & (err["extraction"] == 0)
    assert pre.sum() >= 5 and grasp.sum() >= 5
    r = (sp.loc[pre, "Pre_Grasp_Force_Threshold"] / g.loc[pre, "Pre_Grasp_Force_Threshold"] - 1).abs()
    assert r.max() < 0.05, r
    for c in ("Grasp_Force_Threshold", "Grasp_Torque_Threshold"):
        r = (sp.loc[grasp, c] / g.loc[grasp, c] - 1).abs()
        assert r.max() < 0.05, (c, r)


def test_runner_output_equals_reference_transcription_on_synthetic_trials(extracted):
    """On the first 4 synthetic trials (the runner's artifacts): smoothed poses bitwise equal to the per-sample
    transcription of the reference, and the four times the same samples."""
    from test_extraction_units import ref_smooth, ref_times
    for tid in sorted(extracted["segments"]["trial_id"])[:4]:
        one = {n: extracted[n][extracted[n]["trial_id"] == tid].reset_index(drop=True)
               for n in ("trials", "poses", "static_transforms", "camera", "surfaces", "smoothed_poses", "segments")}
        want = ref_smooth(one["poses"])
        for c in ("x", "y", "z", "rx", "ry", "rz"):
            np.testing.assert_array_equal(one["smoothed_poses"][c].to_numpy(), want[c])
        seg = one["segments"].iloc[0]
        assert (seg["start"], seg["contact"], seg["extraction"], seg["end"]) == ref_times(one, want)
