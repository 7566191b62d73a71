"""Checkpoint helpers: the parameter fingerprint and the final variables' round trip."""

import numpy as np

from vot_jax import checkpoint


def test_params_sha256_depends_on_values_and_names_not_on_insertion_order():
  a = {"x": np.ones(3, np.float32), "y": {"k": np.zeros((2, 2), np.float32)}}
  b = {"y": {"k": np.zeros((2, 2), np.float32)}, "x": np.ones(3, np.float32)}
  assert checkpoint.params_sha256(a) == checkpoint.params_sha256(b)
  c = {"x": np.ones(3, np.float32), "y": {"k": np.full((2, 2), 1e-30, np.float32)}}
  assert checkpoint.params_sha256(a) != checkpoint.params_sha256(c)
  d = {"z": np.ones(3, np.float32), "y": {"k": np.zeros((2, 2), np.float32)}}
  assert checkpoint.params_sha256(a) != checkpoint.params_sha256(d)


def test_variables_round_trip(tmp_path):
  import jax

  tree = {"params": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}}
  checkpoint.save_variables(tmp_path / "variables", tree)
  target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
  back = checkpoint.restore_variables(tmp_path / "variables", target)
  assert checkpoint.params_sha256(back) == checkpoint.params_sha256(tree)
