"""Describing the stage graph for people: a line on every parameter (read from its declaration's comment), and the
graph in Graphviz dot.

A parameter's description is the comment on its line of the STAGE dict (`"k": None,  # None = the elbow's k`), else
the comment lines right above it; a parameter with neither is listed without one. Parameters spread into the dict
from a module-level dict (`**vision.VISION_DEFAULTS`, or `**NAME` defined or imported in the module) take their
descriptions from that dict's comments, by the same rule.
"""
from __future__ import annotations

import ast
import importlib
import io
import sys
import tokenize
import types
from pathlib import Path


def _comments(source: str) -> dict[int, str]:
    """{line: comment text} of every comment in the source."""
    out = {}
    try:
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                out[tok.start[0]] = tok.string.lstrip("#").strip()
    except (tokenize.TokenError, IndentationError):
        pass
    return out


def _params_node(tree: ast.Module) -> ast.Dict | None:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "STAGE" for t in node.targets) \
                and isinstance(node.value, ast.Dict):
            for k, v in zip(node.value.keys, node.value.values):
                if isinstance(k, ast.Constant) and k.value == "params" and isinstance(v, ast.Dict):
                    return v
    return None


def module_param_docs(source: str, module=None) -> dict[str, str]:
    """{param: one-line description} from the comments of a stage module's STAGE["params"]; with the module (its
    object), also those of the dicts spread into it."""
    node = _params_node(ast.parse(source))
    return {} if node is None else _dict_docs(node, source, module, set())


def _dict_docs(node: ast.Dict, source: str, module, seen: set) -> dict[str, str]:
    """{key: description} of a dict display's string keys; a `**spread` contributes its own dict's descriptions
    (a later key's description replaces a spread one, as its value does)."""
    comments = _comments(source)
    lines = source.splitlines()
    out = {}
    for k, v in zip(node.keys, node.values):
        if k is None:   # **spread
            out.update(_spread_docs(v, module, seen))
            continue
        if not isinstance(k, ast.Constant) or not isinstance(k.value, str):
            continue
        text = comments.get(k.lineno)
        if text is None:   # the comment block right above the key
            above, n = [], k.lineno - 1
            while n >= 1 and lines[n - 1].strip().startswith("#"):
                above.insert(0, comments.get(n, ""))
                n -= 1
            text = " ".join(above)
        if text:
            out[k.value] = " ".join(text.split())
    return out


def _spread_docs(expr: ast.expr, module, seen: set) -> dict[str, str]:
    """The descriptions of a spread `**NAME` or `**MODULE.NAME` (a module-level dict display), else none."""
    if module is None:
        return {}
    if isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name):
        owner = getattr(module, expr.value.id, None)
        return _assigned_docs(owner, expr.attr, seen) if isinstance(owner, types.ModuleType) else {}
    if isinstance(expr, ast.Name):
        return _assigned_docs(module, expr.id, seen)
    return {}


def _assigned_docs(module, name: str, seen: set) -> dict[str, str]:
    """The descriptions of the dict display assigned to `name` at the top of a module, or of the module it is
    imported from (`from M import name`)."""
    path = getattr(module, "__file__", None)
    if not path or not str(path).endswith(".py") or (path, name) in seen:   # seen: the spreads being resolved
        return {}
    seen = seen | {(path, name)}
    source = Path(path).read_text()
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict) \
                and any(isinstance(t, ast.Name) and t.id == name for t in node.targets):
            return _dict_docs(node.value, source, module, seen)
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    try:
                        origin = importlib.import_module(node.module)
                    except ImportError:
                        return {}
                    return _assigned_docs(origin, alias.name, seen)
    return {}


def param_docs(stages) -> dict[tuple[str, str], str]:
    """{(stage, param): description} for every stage's parameters that have one."""
    out = {}
    for st in stages:
        mod = sys.modules.get(st.module)
        if mod is None or not getattr(mod, "__file__", None):
            continue
        for name, text in module_param_docs(Path(mod.__file__).read_text(), mod).items():
            if name in st.params:
                out[(st.name, name)] = text
    return out


def dot(stages) -> str:
    """The graph in Graphviz dot: a box per stage, an ellipse per artifact, an edge per read and write."""
    def q(s):
        return '"' + str(s).replace('"', r'\"') + '"'
    lines = ["digraph acqlib {", "  rankdir=LR;", "  node [fontname=Helvetica, fontsize=10];"]
    produced = {o for st in stages for o in st.outputs}
    artifacts = sorted(produced | {i for st in stages for i in st.inputs})
    for a in artifacts:
        style = "" if a in produced else ", style=dashed"
        lines.append(f"  {q('a:' + a)} [label={q(a)}, shape=ellipse{style}];")
    for st in stages:
        extra = ", style=dashed" if st.on_demand else ""
        lines.append(f"  {q('s:' + st.name)} [label={q(st.name)}, shape=box{extra}];")
        for i in st.inputs:   # an optional input (read when it exists, never built for the reader): dashed
            extra = " [style=dashed]" if i in st.optional_inputs else ""
            lines.append(f"  {q('a:' + i)} -> {q('s:' + st.name)}{extra};")
        for o in st.outputs:
            lines.append(f"  {q('s:' + st.name)} -> {q('a:' + o)};")
    lines.append("}")
    return "\n".join(lines) + "\n"
