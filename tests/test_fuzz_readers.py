"""Property-based fuzzing of the CSV and MCAP readers (hypothesis): random truncations, byte flips, inserted rows or
bytes, and non-numeric or huge cells. A reader never raises (nor blocks), and every trial found on disk comes out of
ingest either accepted (finite, in-range tables) or excluded (one row with a rule and a file).

The default budget is small enough for CI (derandomized, so it is the same examples every run); the `slow` tests run
a larger random budget: `python3 -m pytest -m slow tests/test_fuzz_readers.py`.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import copy_trials, run_stage
from stages.common import raw
from stages import ingest

PARAMS = dict(ingest.STAGE["params"])
FAST = settings(max_examples=25, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SLOW = settings(max_examples=400, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

CELLS = st.sampled_from(["", " ", "abc", "nan", "inf", "-inf", "1e308", "-1e308", "1e400", "1e30", "0x1p3", "1,2",
                         '"', "\x00", "\u00e9", "--1", "1e", "NaN", "0"])


def _damage(data: bytes, op) -> bytes:
    kind = op[0]
    if kind == "truncate":
        return data[: int(op[1] * len(data))]
    if kind == "flip":
        out = bytearray(data)
        for pos, x in op[1]:
            if out:
                out[int(pos * (len(out) - 1))] ^= x
        return bytes(out)
    if kind == "insert_bytes":
        i = int(op[1] * len(data))
        return data[:i] + op[2] + data[i:]
    lines = data.decode("utf-8", "replace").split("\n")
    i = 1 + int(op[1] * max(len(lines) - 2, 0))
    if kind == "insert_row":
        lines.insert(i, op[2])
    elif kind == "cell":
        cells = lines[i].split(",") if i < len(lines) else [""]
        cells[int(op[2] * (len(cells) - 1))] = op[3]
        lines[i] = ",".join(cells)
    elif kind == "duplicate_rows":
        lines = lines[:i] + lines[i:i + op[2]] * 2 + lines[i + op[2]:]
    return "\n".join(lines).encode("utf-8", "surrogateescape")


FRACTION = st.floats(0, 1, allow_nan=False)
BYTE_OPS = st.one_of(
    st.tuples(st.just("truncate"), FRACTION),
    st.tuples(st.just("flip"), st.lists(st.tuples(FRACTION, st.integers(1, 255)), min_size=1, max_size=8)),
    st.tuples(st.just("insert_bytes"), FRACTION, st.binary(min_size=1, max_size=64)),
)
TEXT_OPS = st.one_of(
    BYTE_OPS,
    st.tuples(st.just("insert_row"), FRACTION,
              st.one_of(st.text(max_size=80), st.lists(CELLS, min_size=1, max_size=15).map(",".join))),
    st.tuples(st.just("cell"), FRACTION, FRACTION, CELLS),
    st.tuples(st.just("duplicate_rows"), FRACTION, st.integers(1, 50)),
)


def _check(rawdir: Path) -> None:
    """Discovery and every reader and ingest never raise; each trial found is accepted or excluded, once."""
    sources = raw.discover(rawdir)
    assert sources, "the damaged trial must still be found"
    for src in sources:
        out = run_stage(ingest, raw.read(src, PARAMS), PARAMS)
        if "exclusions" in out:
            exc = out["exclusions"]
            assert len(exc) == 1 and exc["rule"].iloc[0] and exc["file"].iloc[0]
            assert exc["trial_id"].iloc[0] == src["trial_id"]
            assert "trials" not in out
        else:
            assert out["trials"]["trial_id"].tolist() == [src["trial_id"]]
            for name in ("poses", "wrenches"):
                values = out[name].drop(columns="trial_id").to_numpy(dtype=float)
                assert np.isfinite(values).all()
            assert (np.diff(out["poses"]["t"].to_numpy()) > 0).all()
            f = out["wrenches"][["fx", "fy", "fz"]].to_numpy()
            assert (np.linalg.norm(f, axis=1) <= PARAMS["max_force_n"]).all()


@pytest.fixture(scope="module")
def csv_trial(synth_raw, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz_csv")
    (tid,) = copy_trials(synth_raw, root, n=1)
    sub, trial = tid.split("/")
    return {"root": root, "sub": sub, "trial": trial,
            "files": {"wp": f"{sub}/{trial}_wrenches_poses.csv", "st": f"{sub}/{trial}_static_transforms.csv",
                      "cam": "camera_intrinsics.csv"}}


def _csv_case(csv_trial, target, op):
    clean = csv_trial["root"]
    with tempfile.TemporaryDirectory(prefix="fuzz-csv-") as tmp:
        rawdir = Path(tmp)
        (rawdir / csv_trial["sub"]).mkdir()
        for rel in csv_trial["files"].values():
            shutil.copy(clean / rel, rawdir / rel)
        # the images are not damaged: a link to the clean folder (the readers follow it)
        (rawdir / csv_trial["sub"] / csv_trial["trial"]).symlink_to(clean / csv_trial["sub"] / csv_trial["trial"])
        p = rawdir / csv_trial["files"][target]
        p.write_bytes(_damage(p.read_bytes(), op))
        _check(rawdir)


TARGETS = st.sampled_from(["wp", "wp", "wp", "st", "cam"])  # mostly the big file


@FAST
@given(target=TARGETS, op=TEXT_OPS)
def test_csv_reader_never_raises_and_accounts_for_the_trial(csv_trial, target, op):
    _csv_case(csv_trial, target, op)


@pytest.mark.slow
@SLOW
@given(target=TARGETS, op=TEXT_OPS)
def test_csv_reader_fuzz_large_budget(csv_trial, target, op):
    _csv_case(csv_trial, target, op)


@pytest.fixture(scope="module")
def mcap_bytes(tmp_path_factory):
    from test_mcap import CAM, make_trial
    from stages.common.synth.mcap_writer import write_trial
    root = tmp_path_factory.mktemp("fuzz_mcap")
    path = write_trial(root, make_trial(n_pose=120, n_wrench=480, n_img=3), CAM, chunk_size=8 * 1024)
    return path.relative_to(root).as_posix(), path.read_bytes()


def _mcap_case(mcap_bytes, op):
    rel, data = mcap_bytes
    with tempfile.TemporaryDirectory(prefix="fuzz-mcap-") as tmp:
        p = Path(tmp) / rel
        p.parent.mkdir(parents=True)
        p.write_bytes(_damage(data, op))
        _check(Path(tmp))


@FAST
@given(op=BYTE_OPS)
def test_mcap_reader_never_raises_and_accounts_for_the_trial(mcap_bytes, op):
    _mcap_case(mcap_bytes, op)


@pytest.mark.slow
@SLOW
@given(op=BYTE_OPS)
def test_mcap_reader_fuzz_large_budget(mcap_bytes, op):
    _mcap_case(mcap_bytes, op)
