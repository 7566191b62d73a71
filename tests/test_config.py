"""TrainConfig: validation, the paper's defaults, identity, and the flags derived from it."""

import argparse
import dataclasses

import pytest

from vot_jax import config
from vot_jax.config import TrainConfig
from vot_jax.models import VARIANTS


def test_config_is_validated_and_defaults_follow_the_paper():
  assert TrainConfig(workdir="w", variant="maxvit").learning_rate == 1e-4
  assert TrainConfig(workdir="w", variant="maxvit2").learning_rate == 1e-4
  assert TrainConfig(workdir="w", variant="maxvit2_ref").learning_rate == 1e-4
  assert set(config.DEFAULT_LR) == set(VARIANTS)  # every model variant can be trained
  assert TrainConfig(workdir="w", variant="swin").learning_rate == 1e-5
  assert TrainConfig(workdir="w", variant="swin", lr=3e-4).learning_rate == 3e-4
  for bad, match in [
    ({"variant": "vit"}, r"variant: 'vit' is not allowed; expected one of: maxvit"),
    ({"batch_size": 0}, r"batch_size: expected an integer >= 1, got 0"),
    ({"precision": "fp16"}, "precision"),
    ({"subset": "ball"}, r"subset: 'ball' is not allowed"),
    ({"seed": 2**31}, r"seed: expected an integer >= 0 and <= 2147483647"),
    ({"lr": 0.0}, r"lr: expected a number > 0"),
    ({"epochs": True}, r"epochs: expected an integer"),  # a bool is not a count
    ({"workdir": ""}, "workdir: required"),
  ]:
    with pytest.raises(ValueError, match=match):
      TrainConfig(**{"workdir": "w", **bad})
  a = TrainConfig(workdir="w1", workers=0, epochs=3)
  b = TrainConfig(workdir="w2", workers=4, epochs=9)  # operational differences only
  assert a.identity() == b.identity()
  cos = [TrainConfig(workdir="w", schedule="cosine", epochs=e).identity() for e in (3, 9)]
  assert cos[0] != cos[1]  # the cosine schedule's length depends on the epochs
  # remat changes what is trained (the same gradients, other roundings) but, off, leaves the
  # identity of every run and sweep cell made before the option as it was.
  assert "remat" not in a.identity()
  assert TrainConfig(workdir="w1", remat=True).identity() == {**a.identity(), "remat": True}


def _parser() -> argparse.ArgumentParser:
  return config.add_flags(argparse.ArgumentParser())


def test_every_field_is_a_flag_with_the_fields_default():
  args = vars(_parser().parse_args(["--workdir", "w", "--variant", "swin",
                                    "--subset", "ball_double"]))
  assert set(args) == {f.name for f in dataclasses.fields(TrainConfig)}
  defaults = TrainConfig(workdir="w", variant="swin", subset="ball_double")
  assert TrainConfig(**args) == defaults


def test_flags_parse_into_the_config():
  args = _parser().parse_args([
    "--workdir", "w", "--model", "swin", "--subset", "ball_single", "--lr", "1e-3",
    "--grad-clip", "1", "--max-train-examples", "8", "--overwrite", "--no-progress", "--remat"])
  cfg = TrainConfig(**vars(args))
  assert cfg.variant == "swin" and cfg.lr == 1e-3 and cfg.grad_clip == 1.0 and cfg.remat
  assert cfg.max_train_examples == 8 and cfg.overwrite and not cfg.progress
  with pytest.raises(SystemExit):  # --variant is required on the command line
    _parser().parse_args(["--workdir", "w", "--subset", "ball_single"])


def test_sweep_fields_are_checked_by_the_same_rule():
  assert set(config.SWEEP_FIELDS) <= {f.name for f in dataclasses.fields(TrainConfig)}
  assert config.check("epochs", 3) is None
  assert config.check("epochs", 0) == "expected an integer >= 1, got 0"
  assert config.check("precision", "fp16").startswith("'fp16' is not allowed")
  assert config.check("lr", None) is None and config.check("epochs", None) is not None
  assert config.default("data_dir") == config.default_data_dir()
  # The resident split: a flag and a spec key, streaming by default, not in the identity.
  assert "cache" in config.SWEEP_FIELDS and config.default("cache") == "none"
  assert config.check("cache", "device") is None and config.check("cache", "gpu") is not None
  args = _parser().parse_args(["--workdir", "w", "--model", "swin", "--subset", "ball_single",
                               "--cache", "device"])
  assert TrainConfig(**vars(args)).identity() == TrainConfig(workdir="w", variant="swin").identity()


def test_other_commands_take_single_fields_as_flags():
  parser = config.add_flags(argparse.ArgumentParser(), ("data_dir", "workers"))
  assert vars(parser.parse_args([])) == {"data_dir": config.default_data_dir(), "workers": 0}
  assert vars(parser.parse_args(["--workers", "2"]))["workers"] == 2
