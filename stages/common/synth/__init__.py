"""Synthetic recordings: the published CSV/PNG/JPG layout (or MCAP) plus ground truth, see generate.py."""
from stages.common.synth.generate import generate_trials, synthesize

__all__ = ["generate_trials", "synthesize"]
