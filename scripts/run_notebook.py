"""Execute a notebook top to bottom, as a user would, without saving its outputs (CI runs this on the default run).

    python3 scripts/run_notebook.py notebooks/explore.ipynb [--cwd DIR]

Exits non-zero, naming the cell, if any cell raises. The kernel starts in --cwd (default: the current directory),
so `catalog` finds that workspace.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebook", help="the .ipynb to execute")
    ap.add_argument("--cwd", default=".", help="directory the kernel starts in (default: here)")
    ap.add_argument("--timeout", type=int, default=600, help="seconds allowed per cell")
    args = ap.parse_args()
    nb = nbformat.read(args.notebook, as_version=4)
    t0 = time.perf_counter()
    client = NotebookClient(nb, timeout=args.timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(Path(args.cwd).resolve())}})
    try:
        client.execute()
    except CellExecutionError as exc:
        print(f"{args.notebook}: a cell failed:\n{exc}", file=sys.stderr)
        return 1
    n = sum(c.cell_type == "code" for c in nb.cells)
    print(f"{args.notebook}: {n} code cells ran without error in {time.perf_counter() - t0:.1f} s (outputs not saved)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
