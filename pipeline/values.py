"""Parameter values as a run takes them: `--set stage.param=value` parsed, and every value (from --set or the
workspace file) checked against the stage's declaration before anything runs."""
from __future__ import annotations

import difflib
import json

from pipeline import params as param_check


SHARED = "shared"  # `--set shared.NAME=VALUE` sets a shared value for every stage that reads it
CONTEXT = "run_context"   # the parameter that tells a report stage what its pages were made from


class UsageError(Exception):
    """A mistake in how the runner was called (unknown stage, parameter or target)."""


def parse_override(text: str) -> tuple[str, str, object]:
    """'stage.param=value' -> (stage, param, value); value as JSON when it parses, else the string."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise UsageError(f"--set expects stage.param=value, got {text!r}")
    key, literal = text.split("=", 1)
    stage, param = key.split(".", 1)
    try:
        value = json.loads(literal)
    except json.JSONDecodeError:
        value = literal
    return stage, param, value


def suggest(name: str, valid) -> str:
    """ "; did you mean X?" for a near miss, else the list of valid names."""
    valid = sorted(dict.fromkeys(valid))
    close = difflib.get_close_matches(name, valid, n=3, cutoff=0.6)
    if close:
        return f"; did you mean {' or '.join(close)}?"
    return f" (valid: {', '.join(valid) or 'none'})"


def canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def check_values(values: dict, stages: dict, shared_decl: dict, origin=lambda st, p: None, file: bool = False) -> None:
    """Refuse a parameter value (from --set, or the workspace file) that names no stage or parameter, or has the
    wrong type or range. stages: {name: Stage}; shared_decl: the shared values' declarations; origin(stage,
    param) says where it was set (None: --set)."""
    def where(stage, name):
        o = origin(stage, name)
        return f"{o}.{stage}.{name}" if o else f"--set {stage}.{name}"

    def how(stage, name, value):   # how to write the value where it was set
        return (f"[parameters.{stage}] {name} = {json.dumps(value)}" if file
                else f"--set {stage}.{name}={json.dumps(value)}")

    for name, value in values.get(SHARED, {}).items():
        if name not in shared_decl:
            raise UsageError(f"{where(SHARED, name)}: no shared value {name!r}{suggest(name, shared_decl)}")
        d = shared_decl[name]
        try:
            param_check.check(SHARED, name, d["default"], value, d.get("choices"), d.get("ranges"), d.get("kinds"),
                              origin=origin(SHARED, name))
        except param_check.ParamError as exc:
            raise UsageError(str(exc)) from None
    for stage, params in values.items():
        if stage == SHARED:
            continue
        if stage not in stages:
            first = next(iter(params), "")
            prefix = f"{origin(stage, first)}.{stage}: " if file else "--set names "
            raise UsageError(f"{prefix}unknown stage {stage!r}{suggest(stage, stages)}")
        st = stages[stage]
        for name, value in params.items():
            if name in st.shared:
                raise UsageError(f"{where(stage, name)} is a shared value, the same for every stage that uses it: "
                                 f"{how(SHARED, name, value)}")
            if name not in st.params:
                near = [s for s in st.shared if s.endswith("_" + name)]   # hold_time -> shared sim_hold_time
                hint = (f"; it reads the shared value {near[0]}: {how(SHARED, near[0], value)}"
                        if near else suggest(name, st.params))
                raise UsageError(f"{where(stage, name) + ': ' if file else ''}stage {stage} has no parameter "
                                 f"{name!r}{hint}")
            try:
                param_check.check(stage, name, st.params[name], value, st.choices.get(name), st.ranges.get(name),
                                  st.kinds.get(name), origin=origin(stage, name))
            except param_check.ParamError as exc:
                raise UsageError(str(exc)) from None
