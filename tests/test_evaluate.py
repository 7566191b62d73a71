"""PE and GP, evaluation over whole test splits, and the evaluate CLI on a trained run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import data, evaluate, parallel

# The same run as tests/test_train.py, so the two share compiled programs.
RUN = [
  "--model",
  "swin",
  "--preset",
  "tiny",
  "--subset",
  "ball_single",
  "--epochs",
  "2",
  "--batch-size",
  "4",
  "--checkpoint-every",
  "2",
  "--log-every",
  "1",
  "--no-progress",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  """A finished tiny run on ball_single (16 train, 5 test); raw ball_double beside it."""
  base = tmp_path_factory.getbasetemp()
  raw = tmp_path_factory.mktemp("raw")
  simulate_dataset(
    raw,
    [get_subset("ball_single"), get_subset("ball_double")],
    n_train=16,
    n_test=5,
    seed=0,
    top_size=(64, 36),
    bottom_size=(160, 120),
    progress=False,
  )
  data_dir, workdir = tmp_path_factory.mktemp("prepared"), tmp_path_factory.mktemp("run")
  env = dict(
    os.environ,
    JAX_PLATFORMS="cpu",
    JAX_COMPILATION_CACHE_DIR=str(base / "jax_cache"),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
  )
  env.pop("XLA_FLAGS", None)
  proc = subprocess.run(
    [
      sys.executable,
      "-m",
      "vot_jax.train",
      *RUN,
      "--manual-dir",
      str(raw),
      "--data-dir",
      str(data_dir),
      "--workdir",
      str(workdir),
    ],
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  return {
    "raw": raw,
    "data": data_dir,
    "workdir": workdir,
    "result": json.loads((workdir / "result.json").read_text()),
  }


def test_prediction_error_is_the_reference_formula():
  rng = np.random.default_rng(0)
  pred = rng.normal(0.3, 0.5, (6, 12, 16)).astype(np.float32)
  label = (rng.random((6, 12, 16)) < 0.3).astype(np.float32)
  by_hand = [np.mean((255 * label[i] - 255 * pred[i]) ** 2) for i in range(6)]
  np.testing.assert_allclose(evaluate.per_video_error(pred, label), by_hand, rtol=1e-5)
  np.testing.assert_allclose(evaluate.prediction_error(pred, label), np.mean(by_hand), rtol=1e-5)
  mask = np.array([1, 1, 0, 1, 0, 0], np.float32)
  np.testing.assert_allclose(
    evaluate.prediction_error(pred, label, mask),
    np.mean([by_hand[i] for i in (0, 1, 3)]),
    rtol=1e-5,
  )
  # A perfect prediction scores 0; predicting 0 everywhere scores 255^2 x occupied fraction.
  assert float(evaluate.prediction_error(label, label)) == 0.0
  np.testing.assert_allclose(
    evaluate.prediction_error(jnp.zeros_like(label), label), 255.0**2 * label.mean(), rtol=1e-5
  )


def test_evaluate_cli_matches_the_training_run(trained, capsys):
  w = trained["workdir"]
  argv = ["--workdir", str(w), "--subset", "ball_single", "--data-dir", str(trained["data"])]
  assert evaluate.main(argv) == 0
  line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert line["pe"] == pytest.approx(trained["result"]["pe"], rel=1e-6)
  assert line["num_videos"] == 5 and line["subset"] == "ball_single"
  saved = np.load(w / "eval" / "ball_single.npz")
  assert saved["pred"].shape == saved["label"].shape == (5, 12, 16)
  assert list(saved["id"]) == sorted(saved["id"], key=lambda s: int(s.split("_")[-1][:-4]))
  np.testing.assert_allclose(saved["error"].mean(), line["pe"], rtol=1e-5)


def test_every_test_video_counts_once_whatever_the_batch(trained):
  mesh = parallel.make_mesh()
  model, variables, config = evaluate.load_trained(trained["workdir"], mesh)
  assert config["variant"] == "swin" and model.image_size == 64
  source = data.open_split("ball_single", "test", image_size=64, data_dir=str(trained["data"]))
  whole = evaluate.evaluate(model, variables, source, 8, mesh)  # 5 videos + 3 padding
  single = evaluate.evaluate(model, variables, source, 1, mesh)
  assert whole["num_videos"] == single["num_videos"] == 5
  np.testing.assert_allclose(whole["error"], single["error"], rtol=1e-4)
  np.testing.assert_allclose(whole["pe"], np.mean(single["error"]), rtol=1e-5)
  assert list(whole["id"]) == [source[i]["id"].decode() for i in range(5)]


def test_evaluate_another_subset_builds_its_data(trained, capsys):
  w = trained["workdir"]
  argv = [
    "--workdir",
    str(w),
    "--subset",
    "ball_double",
    "--data-dir",
    str(trained["data"]),
    "--manual-dir",
    str(trained["raw"]),
  ]
  assert evaluate.main(argv) == 0
  line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert line["subset"] == "ball_double" and line["trained_on"] == "ball_single"
  assert json.loads((w / "eval" / "ball_double.json").read_text())["pe"] == line["pe"]
  assert all("Double" in i for i in np.load(w / "eval" / "ball_double.npz")["id"])


def test_unfinished_or_missing_workdir_is_a_clear_error(tmp_path, capsys):
  assert evaluate.main(["--workdir", str(tmp_path), "--subset", "ball_single"]) == 2
  assert "config.json: no such file" in capsys.readouterr().err
  (tmp_path / "config.json").write_text(json.dumps({"variant": "swin"}))
  with pytest.raises(ValueError, match=r"not a vot_jax\.train config"):
    evaluate.load_trained(tmp_path)
  config = {
    "variant": "swin",
    "preset": "tiny",
    "precision": "float32",
    "subset": "ball_single",
    "batch_size": 4,
  }
  (tmp_path / "config.json").write_text(json.dumps({"config": config}))
  with pytest.raises(FileNotFoundError, match="has not finished training"):
    evaluate.load_trained(tmp_path)
