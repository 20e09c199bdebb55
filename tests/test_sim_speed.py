"""The simulator's speed work: what it skips changes nothing it should not (issue 12, Speed).

The bookkeeping refactors (bond loads in one pass, tine points once per step, one client per process) are checked
against the code they replaced by `benchmarks/bench_rollouts.py --before-ref REF` (every row, every column); these
tests keep the properties that make them safe.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from stages.common.sim import executor, foods
from stages.common.sim._pb import p

F = foods.load_foods()


@pytest.fixture(scope="module")
def acts(paper_actions):
    return {a["action"]: a for a in paper_actions.to_dict("records")}


def _rows(food, act, trials=1, seed=3, **kw):
    return pd.DataFrame(executor.run_food(food, F[food], [act], trials, seed, executor.SimParams(**kw)))


def test_a_trial_does_not_depend_on_what_the_process_client_ran_before(acts):
    """run_food reuses one client per process (resetSimulation before every trial): the same rows after other foods
    ran in it as in a fresh client."""
    first = _rows("fries", acts["TA"])
    _rows("mashed_potatoes", acts["VS"])   # bonds, grips and many bodies in between
    again = _rows("fries", acts["TA"])
    p.disconnect(physicsClientId=executor._client())   # the next call connects a fresh client
    fresh = _rows("fries", acts["TA"])
    pd.testing.assert_frame_equal(first, again)
    pd.testing.assert_frame_equal(first, fresh)


def _approach_steps(monkeypatch) -> list[int]:
    """Steps simulated in each approach from now on (stepSimulation counted while _Rollout.approach runs)."""
    out, step, approach = [], p.stepSimulation, executor._Rollout.approach

    def counted(*a, **k):
        out[-1] += 1
        return step(*a, **k)

    def run(self):
        out.append(0)
        monkeypatch.setattr(p, "stepSimulation", counted)
        try:
            return approach(self)
        finally:
            monkeypatch.setattr(p, "stepSimulation", step)
    monkeypatch.setattr(executor._Rollout, "approach", run)
    return out


def test_a_settled_pile_skips_the_free_approach_and_the_old_spin_bound_skips_nothing(acts, monkeypatch):
    """A settled pile's grains keep turning at up to 0.02 rad/s (their surface moves far below skip_still): with the
    default skip_spin (0.03) the free-space approach is skipped; with a bound of 0.001 rad/s a pile never counts as
    still, so the rollout is exactly the one that simulates every approach step. Rice and mashed potato both."""
    steps = _approach_steps(monkeypatch)
    for food in ("rice", "mashed_potatoes"):
        fast = _rows(food, acts["VS"])
        old = _rows(food, acts["VS"], skip_spin=0.001)
        full = _rows(food, acts["VS"], approach_skip=False)
        n_fast, n_old, n_full = steps[-3:]
        assert n_fast < 0.5 * n_old and n_old == n_full, (food, steps[-3:])   # most of the approach skipped
        pd.testing.assert_frame_equal(old, full)
        assert abs(fast["sim_duration"].iloc[0] - old["sim_duration"].iloc[0]) < 1.0   # the skipped time is counted


def test_a_steady_load_near_the_grip_limit_ends_the_hold_with_the_same_row(acts):
    """rest_steady_loads: a sandwich held on VS's tines (trial 1) has a grip loaded near its limit (0.92 of it) but
    steady. The hold ends early instead of running the full 3 s, and the row is the same but for the time held.
    Without the rule that rollout never counts as at rest. (Jello's A4 showed it before foods other than rice and mashed potatoes
    ran at the 1/480 s step, A3 before jello's grip came from the gel's modulus and wet friction, A5 before
    approaches started 5 cm out, sandwich's A5 before stop 40's grip.)"""
    steady = _rows("sandwich", acts["VS"], trials=2)
    never = _rows("sandwich", acts["VS"], trials=2, rest_steady_loads=False)
    assert never["sim_duration"].iloc[1] - steady["sim_duration"].iloc[1] > 2.0   # 3 s hold against ~0.5 s
    assert steady["success"].iloc[1]
    pd.testing.assert_frame_equal(steady.drop(columns="sim_duration"), never.drop(columns="sim_duration"))


def test_bonds_break_at_their_strength_in_the_one_pass_check(acts):
    """A fry's halves part when their bond's load reaches it (the check reads every bond's load, then removes the
    broken ones): a weak bond breaks under the fork, a strong one holds."""
    weak = dict(F["fries"], part_strength=1e-4)
    strong = dict(F["fries"], part_strength=1e3)
    r_weak = executor.run_food("fries", weak, [acts["TV"]], 1, 3, executor.SimParams())[0]
    r_strong = executor.run_food("fries", strong, [acts["TV"]], 1, 3, executor.SimParams())[0]
    assert r_weak["broken"] and not r_strong["broken"]



def test_the_pile_frozen_for_the_hold_gives_the_same_rows(acts, monkeypatch):
    """sleep_pile: the grains down in the pile sleep through the hold. Nothing they could act on is frozen (gripped
    grains, grains at the fork, and the grains bonded to or touching a raised one stay awake), so a rollout whose
    grains stay on the fork is the same, every column, as with every grain simulated (one where a grain falls back
    onto the pile may differ: it lands on a frozen pile). The freeze is real: simulated, those grains still shift
    by up to a millimetre in the hold; frozen, they stay put."""
    frozen, moved = [], []
    freeze, hold = executor._Trial.freeze_pile, executor._Rollout.hold

    def freeze_recorded(self):
        n = freeze(self)
        frozen.append(n)
        return n

    def hold_measured(self):
        tr = self.tr
        pos = lambda: np.array([p.getBasePositionAndOrientation(b, physicsClientId=tr.cid)[0] for b in sorted(tr.by_id)])
        before = pos()
        hold(self)
        moved.append(np.linalg.norm(pos() - before, axis=1))
    monkeypatch.setattr(executor._Trial, "freeze_pile", freeze_recorded)
    monkeypatch.setattr(executor._Rollout, "hold", hold_measured)
    # rollouts that lift part of the pile (16 of potato's 36 grains) and leave the rest to shift, simulated, in the
    # hold (potato A8 at seed 6: 0.39 mm at its 1/480 s step; TA at seed 3, used before, shifts only 0.17 mm there)
    for food, act, seed in (("mashed_potatoes", "A8", 6), ("rice", "A8", 3)):
        # the full 3 s hold (no early end), so that the simulated pile has time to shift
        asleep = _rows(food, acts[act], seed=seed, rest_stop=False)
        simulated = _rows(food, acts[act], seed=seed, sleep_pile=False, rest_stop=False)
        pd.testing.assert_frame_equal(asleep, simulated)
        # the pile's grains (down at the plate in both runs): how far they moved in the hold
        pile = moved[-2] < 1e-4
        assert pile.sum() >= 0.5 * F[food]["count"]   # most of the pile slept ...
        assert moved[-1][pile].max() > 3e-4            # ... where, simulated, some grain moved
    assert len(frozen) == 2 and min(frozen) >= 0.5 * min(F["mashed_potatoes"]["count"], F["rice"]["count"])


def test_a_grip_that_held_nothing_takes_hold_where_its_piece_now_is(acts, monkeypatch):
    """A potato grain gripped at the edge of a tine: once no tine sample is inside it its grip holds nothing and the
    grain settles a little; when a sample is inside again the grip takes hold there, as after a slip. It used to
    take hold at its old anchor, pulling the grain back up 0.17 mm every 0.125 s through the whole hold (8.2 mm of
    upward travel in this rollout's 3 s), so the hold never came to rest. Now each gripped grain travels up 0.18 mm
    in the hold, and the hold ends early."""
    up: dict[int, float] = {}
    step = executor._Trial.step

    def recorded(self):
        out = step(self)
        if self.t_hold > 0:   # in the hold: the fork is still
            z = {b: p.getBasePositionAndOrientation(b, physicsClientId=self.cid)[0][2] for b in self.grips}
            for b, zb in z.items():
                up[b] = up.get(b, 0.0) + max(0.0, zb - getattr(self, "_z", {}).get(b, zb))
            self._z = z
        return out
    monkeypatch.setattr(executor._Trial, "step", recorded)
    prm = executor.SimParams()
    pile = executor.settled_pile("mashed_potatoes", F["mashed_potatoes"], prm)
    row = executor.run_trial(executor._client(), acts["VS"], "mashed_potatoes", F["mashed_potatoes"],
                             executor.trial_seed(0, "mashed_potatoes", 0), prm, settled=pile)
    assert up and max(up.values()) < 1e-3, up
    assert row["success"] and row["sim_duration"] < 3.0   # the hold came to rest (5.3 s with the full hold)
