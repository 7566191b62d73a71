"""The VOT model family (MaxViT, MaxViT-2 and Swin-T encoders) as flax.linen modules."""

import warnings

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

# `python -m vot_jax.models.import_torch` runs the module this package has already imported
# (for the function of the same name); runpy warns about that, harmlessly.
warnings.filterwarnings(
  "ignore", r"'vot_jax\.models\.import_torch' found in sys\.modules", RuntimeWarning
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
