"""The engine (pipeline/) names no domain: what it knows of recordings, foods or trials comes from the stage package's
declarations (SOURCES, EXCLUSION_KEY, LIBRARIES, COMMANDS, ENGINE_HOOKS). The scan reads each module's syntax tree,
so docstrings and comments (which may explain with an example) are left out, and so are keyword names at a call
site (argparse's `action=`), whose definitions are scanned where the engine defines them."""
from __future__ import annotations

import ast
import re

from conftest import REPO

# Words of the feeding domain, as whole words of an identifier (split at _ and case changes) or of a string.
DOMAIN = {
    "trial", "trials", "food", "foods", "participant", "participants", "subject", "subjects", "recording",
    "recordings", "raw", "mask", "masks", "outcome", "outcomes", "observed", "rollout", "rollouts", "medoid",
    "medoids", "schema", "pose", "poses", "wrench", "wrenches", "mcap", "paper", "manual", "robot", "robots",
    "fork", "forks", "spoon", "utensil", "utensils", "plate", "plates", "camera", "image", "images", "depth",
    "calibration", "calibrate", "library", "template", "templates", "action", "actions", "bite",
    "acquisition", "haptic", "synth", "synthetic", "synthesise", "synthesize", "grape", "spinach", "kmedoids",
}
# Names of outside libraries' APIs that happen to contain such a word (pyarrow's, argparse's).
LIBRARY_API = {"read_schema", "RawDescriptionHelpFormatter"}


def _words(text: str) -> set[str]:
    parts = re.findall(r"[A-Za-z][a-z]*|[A-Z]+(?![a-z])", text)
    return {p.lower() for p in parts}


def _docstrings(tree) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                ids.add(id(first.value))
    return ids


def domain_words(source: str) -> list[tuple[int, str]]:
    """(line, text) of every identifier, argument name or string constant with a domain word."""
    tree = ast.parse(source)
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        texts = []
        if isinstance(node, ast.Name):
            texts = [node.id]
        elif isinstance(node, ast.Attribute):
            texts = [node.attr]
        elif isinstance(node, ast.arg):
            texts = [node.arg]
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            texts = [node.name]
        elif isinstance(node, ast.alias):
            texts = [node.asname or node.name]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            texts = [node.value]
        for text in texts:
            if text not in LIBRARY_API and _words(text) & DOMAIN:
                found.append((getattr(node, "lineno", 0), text[:70]))
    return found


def test_the_scan_finds_domain_words_in_code_but_not_in_docstrings_or_comments():
    src = ('"""Reads trials."""\n# the food frame\ndef f(trial_id, n):\n    """per food"""\n'
           '    x.add_argument(action="store")\n    return n * 2, "rollouts done", pq.read_schema(p)\n')
    assert sorted(t for _, t in domain_words(src)) == ["rollouts done", "trial_id"]


def test_the_engine_names_no_domain_word():
    hits = {f.name: domain_words(f.read_text()) for f in sorted((REPO / "pipeline").glob("*.py"))}
    hits = {name: h for name, h in hits.items() if h}
    assert hits == {}, "\n".join(f"pipeline/{name}:{line}: {text!r}" for name, h in hits.items() for line, text in h)
