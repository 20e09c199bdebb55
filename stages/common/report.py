"""Small helpers for the HTML reports: self-contained pages with figures embedded as PNG."""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path



class _LazyPyplot:
    """matplotlib.pyplot, imported on first use with the headless Agg backend: importing a report stage (every acqlib
    command imports every stage) neither costs pyplot's import nor switches the process's backend."""

    def __getattr__(self, name):
        import matplotlib
        if "matplotlib.pyplot" not in __import__("sys").modules:
            matplotlib.use("Agg")  # reports are written headless, in worker processes
        import matplotlib.pyplot
        return getattr(matplotlib.pyplot, name)


plt = _LazyPyplot()


def figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def img_tag(png: bytes, alt: str = "") -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def table_html(df, float_format="{:.3g}".format, index=False) -> str:
    return df.to_html(index=index, float_format=float_format, border=0, classes="tbl")


def run_context(info: dict, load, param) -> dict:
    """The engine's "run_context" hook (stages/__init__.py ENGINE_HOOKS): what a run's report pages were made from,
    in this package's words. info: the engine's part (data root, recordings, imports, parameters that differ from
    the defaults, commit); load(name, columns): an artifact (or those of its columns) as it is now, or None;
    param(stage, name): a parameter's value in this run."""
    out = dict(info)
    trials, points, exc = (load(name, ["trial_id"]) for name in ("trials", "schema_points", "exclusions"))
    if trials is not None:   # every trial found is in `trials` (ingest kept it) or in `exclusions`, or both
        found = set(trials["trial_id"].astype(str)) | (set(exc["trial_id"].astype(str)) - {""} if exc is not None
                                                          else set())
        n_exc = int(exc["trial_id"].replace("", None).nunique()) if exc is not None else 0
        out["trials"], out["accepted"] = len(found), len(found) - n_exc
    else:
        out["trials"] = out["accepted"] = None
    out["schema_points"] = None if points is None else int(len(points))
    raw = Path(info["raw"])
    # acqlib synth writes its ground truth beside the recordings
    out["recordings"] = ("imported schema points" if info.get("imports") else
                         "synthetic (acqlib synth)" if (raw / "ground_truth" / "trials.csv").is_file() else "recorded")
    out["rollouts_per_pair"] = param("rollouts", "sim_trials")
    return out


def provenance(params: dict) -> str:
    """The line a report page opens with: what it was made from (params["run_context"], given by the runner to
    every stage that writes pages); "" without it (a stage called directly)."""
    ctx = (params or {}).get("run_context")
    if not ctx:
        return ""
    parts = [f"data root <code>{html.escape(str(ctx.get('data')))}</code>"]
    if ctx.get("imports"):
        parts.append("schema points imported from " + ", ".join(
            f"<code>{html.escape(str(p))}</code>" for p in ctx["imports"].values()))
    else:
        n, ok = ctx.get("trials"), ctx.get("accepted")
        parts.append(f"{html.escape(str(ctx.get('recordings')))} recordings <code>{html.escape(str(ctx.get('raw')))}"
                     f"</code>: " + ("trials not read yet" if n is None else f"{n} trials, {ok} accepted"))
    if ctx.get("schema_points") is not None:
        parts.append(f"{ctx['schema_points']} schema points")
    if ctx.get("rollouts_per_pair") is not None:
        parts.append(f"{ctx['rollouts_per_pair']} rollouts per (food, action) pair")
    changed = ctx.get("changed") or {}
    parts.append("parameters: " + (", ".join(
        f"<code>{html.escape(k)}={html.escape(_short(v['value']))}</code> ({html.escape(v['source'])})"
        for k, v in changed.items()) if changed else "all defaults"))
    commit = ctx.get("commit")
    parts.append(f"commit <code>{commit[:10]}</code>{' (uncommitted changes)' if ctx.get('dirty') else ''}"
                 if commit else "commit unknown (not a git checkout)")
    return f'<p class="provenance">Made from: {"; ".join(parts)}.</p>'


def _short(value) -> str:
    import json
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 40 else text[:37] + "..."


def page(title: str, sections: list[tuple[str, str]], params: dict | None = None) -> bytes:
    """A complete HTML page; sections are (heading, inner HTML). params: the stage's parameters, so that the page
    opens with its provenance line (what it was made from)."""
    body = "\n".join(f"<h2>{html.escape(h)}</h2>\n{content}" for h, content in sections)
    line = provenance(params)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}}img{{max-width:100%}}
.tbl{{border-collapse:collapse;font-size:90%}}.tbl td,.tbl th{{padding:2px 6px;border-bottom:1px solid #ddd}}
.provenance{{font-size:85%;color:#444;background:#f4f4f4;padding:4px 8px;border-left:3px solid #888}}</style>
</head><body><h1>{html.escape(title)}</h1>
{line}
{body}
</body></html>
""".encode()


def safe_name(text: str, limit: int = 80) -> str:
    """A file-name-safe, bounded form of a name that came from disk or metadata (trial ids, food names).

    Anything but letters, digits, '-', '_' and '.' becomes '_' (so NUL, '/' and '..' cannot escape a folder); a name
    longer than `limit` keeps its head and a short hash of the whole, so two long names stay distinct."""
    import hashlib
    import re
    clean = re.sub(r"[^A-Za-z0-9._-]", "_", str(text)).strip(".") or "_"
    if len(clean) > limit:
        clean = f"{clean[:limit - 9]}-{hashlib.sha256(str(text).encode()).hexdigest()[:8]}"
    return clean
