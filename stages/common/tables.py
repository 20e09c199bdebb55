"""Cheap access to the per-trial tables stages receive, for the per-trial stages.

A trial holds a few hundred rows, where each pandas operation (list indexing df[[...]], boolean masks, sort_values,
row Series, groupby, DataFrame from row dicts) costs more than the numeric work itself. Taking each needed column out
once as a numpy array, and building each output table once, keeps the per-trial overhead small.
"""
from __future__ import annotations

import numpy as np
import pandas as pd


def by_trial(table: pd.DataFrame | None) -> dict:
    """{trial_id: rows}; the table itself when it holds one trial (the runner's per-trial slices: no grouping)."""
    if table is None or len(table) == 0 or "trial_id" not in table:
        return {}
    ids = table["trial_id"].to_numpy()
    if (ids == ids[0]).all():
        return {ids[0]: table}
    return {k: table.iloc[v] for k, v in table.groupby("trial_id", sort=False).indices.items()}


def matrix(df: pd.DataFrame, names, dtype=float, order: np.ndarray | slice = slice(None)) -> np.ndarray:
    """(N, len(names)) array of the columns (rows taken in `order`): df[list(names)].to_numpy(dtype), without the
    sub-frame. Column-major like pandas' own result, since layout-sensitive numpy (einsum) rounds by layout."""
    return np.vstack([df[c].to_numpy(dtype=dtype)[order] for c in names]).T


def sort_order(values: np.ndarray) -> np.ndarray | slice:
    """Index that puts values in stable-sort order (NaN last, as sort_values does).

    Recorded tables come in order, so this is almost always slice(None): no sort and no copy.
    """
    v = np.asarray(values)
    if len(v) < 2 or bool(np.all(v[1:] >= v[:-1])):
        return slice(None)
    return np.argsort(v, kind="stable")


# What this pandas infers for a list of str: "str" (Arrow-backed) in pandas 3, object before it.
_STR_DTYPE = pd.Series(["x"]).dtype
# Exact value types whose list pandas infers as one plain dtype (a list of Python ints as int64 while they fit).
_PLAIN = {float: np.float64, np.float64: np.float64, int: np.int64, np.int64: np.int64, bool: np.bool_,
          np.bool_: np.bool_, bytes: object}


def column(values: list):
    """The array pandas infers for a list (pd.Series(values).dtype), built directly when every value has one and the
    same plain type (float, int, bool, str or bytes, or numpy's float64, int64, bool): pandas' inference costs about
    10 us a column whatever its length, most of what a one-row table costs. Any other list is returned as it is, for
    pandas to infer (mixed types, None or NaN among strings, other numpy types, ints beyond int64)."""
    if not values:
        return values
    t = type(values[0])
    if t is not str and t not in _PLAIN or any(type(v) is not t for v in values):
        return values
    if t is str:
        return pd.array(values, dtype=_STR_DTYPE) if _STR_DTYPE != object else np.array(values, dtype=object)
    try:
        return np.array(values, dtype=_PLAIN[t])
    except OverflowError:  # an int beyond int64: pandas decides (uint64 or object)
        return values


def frame(rows: list[dict], columns) -> pd.DataFrame:
    """A table of row dicts with exactly these columns, in order, built column by column (several times faster than
    from the list of dicts; dtypes inferred as pd.DataFrame(rows) does, see column()). No rows: the empty table with
    the columns."""
    if not rows:
        return pd.DataFrame(columns=list(columns))
    # the dict is in column order, so no columns= (which costs another 50-130 us a table, to reindex by it)
    return pd.DataFrame({c: column([r[c] for r in rows]) for c in columns})
