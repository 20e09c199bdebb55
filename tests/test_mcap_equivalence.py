"""The same synthetic trials written as CSV/PNG/JPG and as MCAP ingest to the same tables.

Inherent differences (asserted as such, not hidden):
- raw_trial source/path, raw_images ref: name the layout ("csv", folder/file vs "mcap", topic@log_time);
- numbers: the CSV prints times with 6 decimals and values with 9 significant digits; the MCAP carries float64. So
  times agree to 1e-6 s and values to ~1e-8 relative (quaternions from the printed Euler angles to ~1e-8; the
  ingested XYZ Euler angles to ~1e-7 near their singularity);
- raw_camera width/height: the CSV reader gives floats, the MCAP reader ints (ingest casts both to int);
- raw_images width/height of the images after the first: 0 in the CSV layout (files not opened), the real size in the
  MCAP layout (read from each message's header);
- image t: stem * 1e-9 in the CSV reader, sec + nanosec * 1e-9 in the MCAP reader (a few hundred ns apart at most).
Pixels are identical: the MCAP colour image carries exactly what the CSV layout's JPEG decodes to, so the first images'
PNG bytes are equal; depth is lossless in both.
"""
from __future__ import annotations

import time

import cv2
import numpy as np
import pandas as pd
import pytest

from stages.common import raw
from stages.common.raw import csv_layout, mcap_layout
from stages import ingest

generate = pytest.importorskip("stages.common.synth.generate")
from stages.common.synth import csv_writer, mcap_writer  # noqa: E402
from conftest import run_stage

N_TRIALS = 3


def write_both(tmp, n):
    cam, trials = generate.generate_trials("small", seed=0)
    csv_dir, mcap_dir = tmp / "csv", tmp / "mcap"
    csv_writer.write_camera(csv_dir, cam)
    ids = []
    for i, tr in enumerate(trials):
        if i >= n:
            break
        csv_writer.write_trial(csv_dir, tr)
        mcap_writer.write_trial(mcap_dir, tr, cam)
        ids.append(tr.trial_id)
    return csv_dir, mcap_dir, ids


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    return write_both(tmp_path_factory.mktemp("equiv"), N_TRIALS)


def read_all(root):
    return {s["trial_id"]: raw.read(s, dict(ingest.STAGE["params"])) for s in raw.discover(root)}


def assert_raw_equal(c, m):
    assert c["raw_problems"].empty and m["raw_problems"].empty
    ct, mt = c["raw_trial"].iloc[0], m["raw_trial"].iloc[0]
    for k in ("trial_id", "participant", "food_raw", "trial"):
        assert ct[k] == mt[k]
    assert (ct["source"], mt["source"]) == ("csv", "mcap") and mt["path"] == ct["path"] + ".mcap"
    for name in ("raw_poses", "raw_wrenches"):
        a, b = c[name], m[name]
        assert list(a.columns) == list(b.columns) and len(a) == len(b)
        np.testing.assert_allclose(a["t"], b["t"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(a.drop(columns="t"), b.drop(columns="t"), rtol=1e-8, atol=2e-8)
    a, b = c["raw_static"], m["raw_static"]
    assert a[["parent", "child"]].equals(b[["parent", "child"]])
    np.testing.assert_allclose(a.iloc[:, 2:].to_numpy(float), b.iloc[:, 2:].to_numpy(float), rtol=1e-8, atol=2e-8)
    pd.testing.assert_frame_equal(c["raw_camera"], m["raw_camera"], check_dtype=False)
    a, b = c["raw_images"], m["raw_images"]
    assert a["kind"].tolist() == b["kind"].tolist() and a["stamp"].tolist() == b["stamp"].tolist()
    np.testing.assert_allclose(a["t"], b["t"], rtol=0, atol=1e-6)
    assert a["encoded"].notna().tolist() == b["encoded"].notna().tolist()
    for kind in ("rgb", "depth"):
        pa = a.loc[a.kind == kind, "encoded"].iloc[0]
        pb = b.loc[b.kind == kind, "encoded"].iloc[0]
        # bytes differ by layout (the CSV's JPEG/PNG files as recorded, MCAP's raw pixels as PNG); pixels do not
        np.testing.assert_array_equal(decoded(pa), decoded(pb), err_msg=f"first {kind} image differs")
    first = a["encoded"].notna()
    assert a.loc[first, ["width", "height"]].equals(b.loc[first, ["width", "height"]])
    assert (a["error"] == "").all() and (b["error"] == "").all()


def decoded(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_raw_tables_equal_across_layouts(layouts):
    csv_dir, mcap_dir, ids = layouts
    c, m = read_all(csv_dir), read_all(mcap_dir)
    assert sorted(c) == sorted(m) == sorted(ids)
    for tid in ids:
        assert_raw_equal(c[tid], m[tid])


def assert_ingested_equal(oc, om):
    for name in ("poses", "wrenches", "static_transforms"):
        a, b = oc[name], om[name]
        num = [col for col in a.select_dtypes("number").columns if col != "t"]
        euler = [col for col in num if col in ("rx", "ry", "rz")]
        num = [col for col in num if col not in euler]
        other = [col for col in a.columns if col not in num + euler + ["t"]]
        assert a[other].equals(b[other])
        if "t" in a:
            np.testing.assert_allclose(a["t"], b["t"], rtol=0, atol=1e-6)      # CSV: 6 decimals
        np.testing.assert_allclose(a[num], b[num], rtol=1e-8, atol=2e-8)       # CSV: 9 significant digits
        # XYZ Euler angles amplify that round-off near their singularity (ry near +-90 deg)
        np.testing.assert_allclose(a[euler], b[euler], rtol=0, atol=1e-6)
    tc, tm = oc["trials"], om["trials"]
    assert (tc["source"] == "csv").all() and (tm["source"] == "mcap").all()
    assert (tc["path"] + ".mcap").tolist() == tm["path"].tolist()
    floats = ["t_start", "t_end", "duration"]
    pd.testing.assert_frame_equal(tc.drop(columns=floats + ["source", "path", "file"]),
                                  tm.drop(columns=floats + ["source", "path", "file"]))
    np.testing.assert_allclose(tc[floats], tm[floats], rtol=0, atol=2e-6)
    pd.testing.assert_frame_equal(oc["camera"], om["camera"])
    a, b = oc["images"], om["images"]
    for pa, pb in zip(a["encoded"], b["encoded"]):
        np.testing.assert_array_equal(decoded(pa), decoded(pb))                    # identical pixels
    pd.testing.assert_frame_equal(a.drop(columns=["encoded", "t"]), b.drop(columns=["encoded", "t"]))
    np.testing.assert_allclose(a["t"], b["t"], rtol=0, atol=1e-6)
    a, b = oc["image_index"], om["image_index"]
    pd.testing.assert_frame_equal(a.drop(columns=["ref", "t"]), b.drop(columns=["ref", "t"]))


def test_ingested_tables_equal_across_layouts(layouts):
    csv_dir, mcap_dir, ids = layouts
    c, m = read_all(csv_dir), read_all(mcap_dir)
    params = dict(ingest.STAGE["params"])
    for tid in ids:
        oc, om = run_stage(ingest, c[tid], params), run_stage(ingest, m[tid], params)
        assert "exclusions" not in oc and "exclusions" not in om
        assert_ingested_equal(oc, om)


def test_acqlib_run_ingests_both_layouts_to_equal_artifacts(layouts, tmp_path):
    from pipeline import catalog, cli
    csv_dir, mcap_dir, ids = layouts
    for name, root in (("csv", csv_dir), ("mcap", mcap_dir)):
        assert cli.main(["run", "ingest", "--raw", str(root), "--data", str(tmp_path / name), "--workers", "1",
                         "--reports", str(tmp_path / "reports"), "--manifests", str(tmp_path / "manifests")]) == 0
    names = ["trials", "poses", "wrenches", "static_transforms", "camera", "images", "image_index"]
    oc = {n: catalog.load(n, tmp_path / "csv") for n in names}
    om = {n: catalog.load(n, tmp_path / "mcap") for n in names}
    assert sorted(oc["trials"]["trial_id"]) == sorted(ids)
    assert catalog.load("exclusions", tmp_path / "mcap").empty
    assert_ingested_equal(oc, om)


def test_one_run_mixes_both_layouts(tmp_path):
    """Half the trials as CSV, half as MCAP, in one raw dir: discovered and ingested together, none lost."""
    csv_dir, mcap_dir, ids = write_both(tmp_path, 2)
    mixed = tmp_path / "mixed"
    import shutil
    shutil.copytree(csv_dir, mixed)
    # trial 1 stays CSV; trial 2 becomes MCAP only
    sub, trial = ids[1].split("/")
    shutil.rmtree(mixed / sub / trial)
    for f in (mixed / sub).glob(f"{trial}_*.csv"):
        f.unlink()
    shutil.copy(mcap_dir / sub / f"{trial}.mcap", mixed / sub / f"{trial}.mcap")
    srcs = raw.discover(mixed)
    assert [(s["trial_id"], s["source"]) for s in srcs] == [(ids[0], "csv"), (ids[1], "mcap")]
    params = dict(ingest.STAGE["params"])
    outs = [run_stage(ingest, raw.read(s, params), params) for s in srcs]
    assert all("exclusions" not in o for o in outs)
    assert [o["trials"]["source"].iloc[0] for o in outs] == ["csv", "mcap"]


@pytest.mark.slow
def test_read_speed_default_dataset(tmp_path):
    """Times both readers over the whole default synthetic dataset (printed; run with -m slow -s)."""
    csv_dir, mcap_dir, ids = write_both(tmp_path, 10_000)
    times = {}
    for name, layout, root in (("csv", csv_layout, csv_dir), ("mcap", mcap_layout, mcap_dir)):
        srcs = layout.discover(root)
        tic = time.perf_counter()
        for s in srcs:
            layout.read(s, {})
        times[name] = time.perf_counter() - tic
    print(f"\n{len(ids)} trials: csv read {times['csv']:.2f} s, mcap read {times['mcap']:.2f} s")
    assert len(srcs) == len(ids)
