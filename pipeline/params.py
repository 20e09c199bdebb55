"""Checking `--set stage.param=value` overrides before any stage runs.

A parameter's type is its default's: a bool takes true/false, an int an integer, a float any finite number, a str a
string, a list a list of the same length whose items have the default items' types, a dict a dict; a default of None
takes any value. A number whose default is >= 0 must be >= 0 (rates, durations, thresholds, counts). A stage may
narrow this in its STAGE dict with "choices" ({param: [allowed values]}) and "ranges" ({param: [low, high]}, either
end None for open, both inclusive), or widen it with "kinds" ({param: JSON kinds it takes, from KINDS}).
"""
from __future__ import annotations

import math


class ParamError(ValueError):
    """An override of the wrong type or out of range; the message is one line, for the user."""


def _kind(value) -> str:
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a JSON object"
    return type(value).__name__


def _fits(default, value) -> bool:
    if default is None:
        return True
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, list):
        if not isinstance(value, list):
            return False
        if not default:
            return True
        if len(value) != len(default):
            return False
        return all(_fits(d, v) for d, v in zip(default, value))
    if isinstance(default, dict):
        return isinstance(value, dict)
    return True


KINDS = {"bool": lambda v: isinstance(v, bool),
         "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
         "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
         "string": lambda v: isinstance(v, str), "list": lambda v: isinstance(v, list),
         "object": lambda v: isinstance(v, dict), "null": lambda v: v is None}


def check(stage: str, name: str, default, value, choices=None, bounds=None, kinds=None, origin: str | None = None) -> None:
    """Raise ParamError naming stage.param and what was expected, if `value` is not a valid override. origin: where
    the value was set, as the message names it (default "--set"; e.g. "acqlib.toml line 7: parameters")."""
    label = f"--set {stage}.{name}" if not origin else f"{origin}.{stage}.{name}"
    if kinds is not None:
        if not any(KINDS[k](value) for k in kinds):
            raise ParamError(f"{label}: expected {' or '.join(kinds)}, got {value!r}")
    elif not _fits(default, value):
        got = f"{value!r}" if not isinstance(value, str) else f"the string {value!r}"
        raise ParamError(f"{label}: expected {_kind(default)} (default {default!r}), got {got}")
    if bounds is not None and value is not None and (not isinstance(value, (int, float)) or isinstance(value, bool)):
        raise ParamError(f"{label}: expected a number (default {default!r}), got {value!r}")
    if choices is not None and value not in choices:
        raise ParamError(f"{label}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if bounds is not None:
            lo, hi = bounds
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ParamError(f"{label}: expected a value in [{'-inf' if lo is None else lo}, "
                                 f"{'inf' if hi is None else hi}], got {value!r}")
        elif isinstance(default, (int, float)) and not isinstance(default, bool) and default >= 0 and value < 0:
            raise ParamError(f"{label}: expected a value >= 0 (default {default!r}), got {value!r}")
