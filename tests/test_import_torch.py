"""import_torch / export_torch: the reference's names and shapes, exact round trips, the
reference's own logits on small models (fixture from bench/reference_parity.py), and errors."""

import functools
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import data, evaluate
from vot_jax.import_torch_cli import main, write_workdir
from vot_jax.models import VARIANTS, create_model, export_torch, import_torch
from vot_jax.models.import_torch import (
  IMPORT_VARIANTS,
  random_variables,
  reference_shapes,
  reference_shift_masks,
  shift_masks_as_windows,
)
from vot_jax.models.swin import shifted_window_mask

# Written by `bench/reference_parity.py REF_DIR --write-fixture tests/data/reference_vot.json`
# with the authors' code and torch: the state_dict names and shapes of each reference model
# built with train.py's arguments, and the reference's logits for small models whose weights
# are random_variables(model, seed) exported with export_torch.
FIXTURE = json.loads((Path(__file__).parent / "data" / "reference_vot.json").read_text())


def _same(a, b) -> bool:
  return jax.tree.structure(a) == jax.tree.structure(b) and jax.tree.all(
    jax.tree.map(lambda x, y: x.dtype == y.dtype and bool(np.array_equal(x, y)), a, b)
  )


@functools.cache
def _tiny(variant):
  model = create_model(variant, "tiny")
  return model, random_variables(model, 0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_round_trip_through_the_reference_names_is_exact(variant):
  model, variables = _tiny(variant)
  state = export_torch(model, variables)
  imported, back = import_torch(variant, state, "tiny")
  assert imported.variant == IMPORT_VARIANTS[variant]  # maxvit2 comes back as maxvit2_ref
  assert _same(back, variables)
  again = export_torch(imported, back)
  assert set(again) == set(state)
  assert all(np.array_equal(again[k], state[k]) for k in state)


@pytest.mark.parametrize("variant", ["maxvit", "maxvit2", "swin"])
def test_names_and_shapes_are_the_reference_state_dicts(variant):
  want = {k: tuple(v) for k, v in FIXTURE["paper_shapes"][variant].items()}
  assert reference_shapes(create_model(IMPORT_VARIANTS[variant])) == want


def _small(variant):
  small = FIXTURE["small"][variant]
  overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in small["overrides"].items()}
  model = create_model(IMPORT_VARIANTS[variant], "tiny", **overrides)
  state = export_torch(model, random_variables(model, FIXTURE["seed"]))
  s = model.image_size
  video = np.random.default_rng(FIXTURE["seed"]).integers(
    0, 256, (1, FIXTURE["frames"], s, s, 3), np.uint8
  )
  # The reference answers 16 x 12 (columns first): this project's output is its transpose.
  want = np.asarray(small["logits"], np.float32).transpose(0, 2, 1)
  return state, overrides, video, want


def _rel(got, want):
  return float(np.abs(got - want).max() / np.abs(want).max())


@pytest.mark.parametrize("variant", ["maxvit", "maxvit2", "swin"])
def test_imported_weights_give_the_reference_logits(variant):
  state, overrides, video, want = _small(variant)
  model, variables = import_torch(variant, state, "tiny", **overrides)
  got = np.asarray(jax.jit(model.apply)(variables, video))
  assert got.shape == (1, 12, 16)
  assert _rel(got, want) < 1e-5  # measured 2-8e-7: float32 summation order
  if variant == "maxvit2":  # the corrected MaxViT-2 does not compute what the reference did
    fixed = create_model("maxvit2", "tiny", **overrides)
    assert _rel(np.asarray(jax.jit(fixed.apply)(variables, video)), want) > 1e-4  # 1.2e-3


def test_swin_masks_as_the_reference_stores_them_are_the_project_masks():
  for window, size in [(4, 4), (4, 8), (4, 12), (7, 7), (7, 56)]:
    got = shift_masks_as_windows(*reference_shift_masks(window), size, window)
    np.testing.assert_array_equal(got, shifted_window_mask(size, size, window, window // 2))


def test_every_problem_is_named_at_once():
  model, variables = _tiny("swin")
  width = model.spatial.out_dim
  state = export_torch(model, variables)
  state["vit.extra.weight"] = np.zeros(3)
  del state["token_learner.net.0.bias"]
  state["to_logits.1.weight"] = state["to_logits.1.weight"][:, :-1]
  state["transformer.layers.0.0.norm.beta"] = np.ones_like(state["transformer.layers.0.0.norm.beta"])
  mask = "vit.stage2.layers.0.1.attention_block.fn.fn.upper_lower_mask"
  state[mask] = np.zeros_like(state[mask])
  with pytest.raises(ValueError) as e:
    import_torch("swin", state, "tiny")
  msg = str(e.value)
  assert "(5 problems)" in msg
  for part in [
    "unknown key 'vit.extra.weight'",
    "missing key 'token_learner.net.0.bias'",
    f"'to_logits.1.weight': shape (192, {width - 1}), expected (192, {width})",
    "'transformer.layers.0.0.norm.beta': a fixed-zero LayerNorm beta buffer must be all zero",
    f"'{mask}': differs from the shifted-window mask",
  ]:
    assert part in msg
  with pytest.raises(ValueError, match="unknown variant 'vit'"):
    import_torch("vit", {})


def test_batch_norm_counts_are_checked_and_ddp_prefixes_dropped():
  model, variables = _tiny("maxvit")
  state = export_torch(model, variables)
  key = "vit.layers.0.0.1.num_batches_tracked"
  assert state[key].shape == () and state[key].dtype == np.int64
  ddp = {f"module.{k}": v for k, v in state.items()}
  assert _same(import_torch("maxvit", ddp, "tiny")[1], variables)
  state[key] = np.array(-1)
  with pytest.raises(ValueError, match=f"'{key}': num_batches_tracked must be"):
    import_torch("maxvit", state, "tiny")


def test_a_workdir_is_refused_for_a_model_its_preset_does_not_build(tmp_path):
  # Evaluation rebuilds the model from the workdir's preset: other sizes would not load.
  model = create_model("swin", "tiny", embed_dim=16)
  with pytest.raises(ValueError, match="is not the model these weights were imported into"):
    write_workdir(str(tmp_path / "w"), model, random_variables(model, 0), preset="tiny",
                  subset="ball_single", source=__file__)
  assert not (tmp_path / "w").exists()


def test_cli_writes_a_workdir_that_evaluate_runs(tmp_path, capsys):
  model, variables = _tiny("swin")
  np.savez(tmp_path / "sd.npz", **export_torch(model, variables))
  workdir = tmp_path / "imported"
  argv = [str(tmp_path / "sd.npz"), "--variant", "swin", "--preset", "tiny",
          "--subset", "ball_single", "--workdir", str(workdir)]
  assert main(argv) == 0
  assert main(argv) == 2  # refuses to replace a run
  assert "already holds a run" in capsys.readouterr().err
  loaded, back, config = evaluate.load_trained(workdir)
  assert loaded == model and config["subset"] == "ball_single"
  assert _same(jax.tree.map(np.asarray, back), variables)
  raw, data_dir = tmp_path / "raw", tmp_path / "data"
  simulate_dataset(raw, [get_subset("ball_single")], n_train=1, n_test=2, seed=0,
                   top_size=(64, 36), bottom_size=(160, 120), progress=False)
  argv = ["--workdir", str(workdir), "--subset", "ball_single", "--data-dir", str(data_dir),
          "--manual-dir", str(raw)]
  assert evaluate.main(argv) == 0
  saved = np.load(workdir / "eval" / "ball_single.npz")
  source = data.open_split("ball_single", "test", image_size=64, data_dir=str(data_dir))
  video = np.stack([source[i]["video"] for i in range(2)])
  np.testing.assert_allclose(saved["pred"], jax.jit(model.apply)(variables, video), rtol=1e-5,
                             atol=1e-5)
