"""The tiny preset of every variant memorises 8 training videos.

This guards the model, the loss, the optimizer and the data alignment together:
the project's own train step (`train.make_train_step`: Adam, the PE loss,
dropout and BatchNorm in training mode) on batches from the project's records,
then the PE in eval mode on the same videos, which must fall below 10% of the
PE of predicting their mean grid. A model that ignores its input, a label
misaligned with its video or a broken gradient cannot get there.

Each video keeps its first frame (0 of the 50): the label is the whole trajectory's, so
the model still has to tie what it sees to the grid, and the steps stay cheap. One recipe
for every variant: Adam at 2e-3 after 20 warm-up steps, cosine decay over MAX_STEPS,
gradients clipped to norm 1. Steps to get below TARGET on the idle 2-core AMD EPYC
(2026-12-17, seeds 0, 1): MaxViT 60, 60; Swin 210, 190; Swin's test 31-33 s alone against
47 s with frames 0 and 48, which took as many steps (2026-12-15, Intel Xeon, seeds 0, 1, 2:
MaxViT 60, 60; MaxViT-2 70; MaxViT-2-ref 80; Swin 210, 220, 230; the earlier per-variant
rates, 3e-3 for the MaxViT variants and 1e-3 clipped for Swin, took MaxViT 80 and Swin 260
and 320).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import MINI_STRIDE

from vot_jax import data, evaluate, parallel, train
from vot_jax.config import VARIANTS, TrainConfig
from vot_jax.models import create_model

VIDEOS = 8
FRAMES = slice(0, 1)  # of the mini records' 7 (every 8th frame): frame 0
MAX_STEPS = 400
EVAL_EVERY = 10
TARGET = 0.10  # training-set PE / PE of the training-mean grid
# Swin, whose raw-pixel patch embedding makes its activations ~100x larger, hovered at
# 0.86-1.1 of the constant for 400 steps at a constant 3e-3 without clipping
# (bench/RESULTS.md); clipping and the warm-up make one rate fit all four variants.
RECIPE = {"lr": 2e-3, "grad_clip": 1.0, "warmup_steps": 20, "schedule": "cosine"}


@pytest.fixture(scope="module")
def memorise_set(mini) -> dict[str, np.ndarray]:
  # The tiny preset's frames, beside the mini records' 32 px.
  size = create_model("maxvit", "tiny").image_size
  data.build_if_missing("ball_single", image_size=size, data_dir=str(mini.data),
                        manual_dir=str(mini.raw), frame_stride=MINI_STRIDE)
  source = data.open_split("ball_single", "train", image_size=size, data_dir=str(mini.data),
                           frame_stride=MINI_STRIDE)
  examples = [source[i] for i in range(VIDEOS)]
  return {"video": np.stack([np.asarray(e["video"])[FRAMES] for e in examples]),
          "label": np.stack([np.asarray(e["label"], np.float32) for e in examples])}


# MaxViT-2 and its reference-merge twin share every layer with MaxViT but the second
# attention's partition: the default run keeps one MaxViT and Swin, `make test-slow` all four.
_SLOW = ("maxvit2", "maxvit2_ref")


@pytest.mark.parametrize("variant", [pytest.param(v, marks=pytest.mark.slow) if v in _SLOW
                                     else v for v in VARIANTS])
def test_tiny_preset_memorises_eight_videos(variant, memorise_set, tmp_path):
  config = TrainConfig(workdir=str(tmp_path), variant=variant, preset="tiny", **RECIPE)
  model = create_model(variant, "tiny")
  optimizer = train.make_optimizer(config, train.learning_rate_schedule(config, MAX_STEPS))
  mesh = parallel.make_mesh()
  state = train.init_state(model, optimizer, config.seed, mesh)
  step = train.jit_train_step(train.make_train_step(model, optimizer), state, mesh)
  batch = parallel.to_global(memorise_set, mesh)
  labels = jnp.asarray(memorise_set["label"])
  baseline = float(evaluate.prediction_error(jnp.broadcast_to(labels.mean(0), labels.shape),
                                             labels))
  predict = jax.jit(lambda variables, video: model.apply(variables, video, train=False))
  ratios = []
  for i in range(1, MAX_STEPS + 1):
    state, _ = step(state, batch)
    if i % EVAL_EVERY == 0:
      pe = float(evaluate.prediction_error(predict(state.variables(), batch["video"]), labels))
      ratios.append(round(pe / baseline, 3))
      if ratios[-1] < TARGET:
        break
  assert ratios[-1] < TARGET, (
      f"{variant}: training-set PE / baseline every {EVAL_EVERY} steps: {ratios}")
