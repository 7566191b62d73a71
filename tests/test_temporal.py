"""Temporal transformer: frame-level causal mask, exact causality, multi-query projections."""

import jax
import numpy as np

from vot_jax.models.temporal import TemporalConfig, TemporalTransformer, frame_causal_mask


def test_frame_causal_mask():
  want = np.array(
    [
      [1, 1, 0, 0, 0, 0],
      [1, 1, 0, 0, 0, 0],
      [1, 1, 1, 1, 0, 0],
      [1, 1, 1, 1, 0, 0],
      [1, 1, 1, 1, 1, 1],
      [1, 1, 1, 1, 1, 1],
    ],
    bool,
  )
  np.testing.assert_array_equal(frame_causal_mask(3, 2), want)


def test_temporal_transformer_is_exactly_frame_causal():
  model = TemporalTransformer(TemporalConfig(depth=2, heads=4, dim_head=8))
  x = jax.random.normal(jax.random.key(0), (2, 6, 3, 16))
  variables = jax.jit(model.init)(jax.random.key(1), x)
  params = variables["params"]
  assert params["layer0_attention"]["kv"]["kernel"].shape == (16, 16)  # one shared K/V head
  assert params["layer0_attention"]["q"]["kernel"].shape == (16, 32)  # 4 query heads of 8
  apply = jax.jit(model.apply)
  base = apply(variables, x)
  t = 2
  changed = x.at[:, t + 1 :].set(jax.random.normal(jax.random.key(2), x[:, t + 1 :].shape))
  out = apply(variables, changed)
  np.testing.assert_array_equal(out[:, : t + 1], base[:, : t + 1])
  assert np.abs(out[:, t + 1 :] - base[:, t + 1 :]).min() > 0
  # Tokens of one frame see each other: changing token 0 of frame t changes token 2 there.
  one = x.at[:, t, 0].add(1.0)
  out = apply(variables, one)
  np.testing.assert_array_equal(out[:, :t], base[:, :t])
  assert np.abs(out[:, t, 2] - base[:, t, 2]).max() > 0
