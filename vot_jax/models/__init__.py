"""The VOT model family (MaxViT, MaxViT-2 and Swin-T encoders) as flax.linen modules."""

from vot_jax.models.import_torch import export_torch, import_torch
from vot_jax.models.vot import (
  PRESETS,
  VARIANTS,
  VOT,
  abstract_variables,
  allowed_overrides,
  count_params,
  create_model,
  flops_per_video,
)

__all__ = [
  "PRESETS",
  "VARIANTS",
  "VOT",
  "abstract_variables",
  "allowed_overrides",
  "count_params",
  "create_model",
  "export_torch",
  "flops_per_video",
  "import_torch",
]
