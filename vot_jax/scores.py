"""Arithmetic on PEs that evaluation and reports share; plain floats, no jax.

PE itself (`evaluate.prediction_error`) runs on devices inside the step; what
is derived from finished PEs lives here, one rule in one place.
"""

from __future__ import annotations


def generalisation_gap(pe_cross: float, pe_scratch: float) -> float:
  """GP: PE of a model on a new test set minus PE of the model trained on that set."""
  return float(pe_cross) - float(pe_scratch)


def skill(pe: float, pe_baseline: float) -> float:
  """1 - PE / PE of a constant on the same videos: 0 for a model no better than the
  constant, 1 for a perfect one, negative for one worse than it."""
  return 1.0 - float(pe) / float(pe_baseline) if pe_baseline > 0 else float("nan")
