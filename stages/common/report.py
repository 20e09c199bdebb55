"""Small helpers for the HTML reports: self-contained pages with figures embedded as PNG."""
from __future__ import annotations

import base64
import html
import io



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


def page(title: str, sections: list[tuple[str, str]]) -> bytes:
    """A complete HTML page; sections are (heading, inner HTML)."""
    body = "\n".join(f"<h2>{html.escape(h)}</h2>\n{content}" for h, content in sections)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}}img{{max-width:100%}}
.tbl{{border-collapse:collapse;font-size:90%}}.tbl td,.tbl th{{padding:2px 6px;border-bottom:1px solid #ddd}}</style>
</head><body><h1>{html.escape(title)}</h1>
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
