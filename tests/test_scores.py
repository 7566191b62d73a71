"""The GP rule."""

import pytest

from vot_jax.scores import generalisation_gap


def test_generalisation_gap():
  assert generalisation_gap(310.0, 120.5) == pytest.approx(189.5)
  assert generalisation_gap(100.0, 150.0) == pytest.approx(-50.0)
