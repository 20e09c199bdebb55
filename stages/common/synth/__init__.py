"""Synthetic recordings: the published CSV/PNG/JPG layout (or MCAP) plus ground truth, see generate.py.

Two entry points the stage package declares for the engine (stages/__init__.py): default_dataset fills an empty
default raw folder (SOURCES["raw"]["when_empty"]), and command is `acqlib synth` (COMMANDS["synth"])."""
from pathlib import Path

from stages.common.synth.generate import generate_trials, synthesize

__all__ = ["command", "default_dataset", "generate_trials", "synthesize"]


def _step(progress):
    """synthesize()'s progress callback (done, total, trial_id) on a progress line made by progress(label, total)."""
    if progress is None:
        return None
    state = {}

    def step(done: int, total: int, trial_id: str) -> None:
        if "bar" not in state:
            state["bar"] = progress("synth", total)
        state["bar"].step()
        if done == total:
            state["bar"].close()
    return step


def default_dataset(raw: Path, log=print, progress=None) -> dict:
    """The embedded default: the default dataset synthesised into an empty raw folder."""
    log(f"{raw} is empty: synthesising the default dataset there (acqlib synth {raw})")
    summary = synthesize(Path(raw), progress=_step(progress))
    log(f"  wrote {summary.get('trials', '?')} trials")
    return summary


def command(args, progress=None) -> int:
    """`acqlib synth DIR [--size --seed --format --scene]`."""
    summary = synthesize(Path(args.dir), size=args.size, seed=args.seed, fmt=args.format, scene=args.scene,
                         progress=_step(progress))
    print(f"wrote {summary.get('trials', '?')} synthetic trials to {args.dir} ({args.format})")
    return 0
