"""`python -m vot_jax import-torch STATE_DICT --variant V --subset S --workdir W`.

Reads a state_dict of the authors' PyTorch VOT (.npz, or with torch installed .pt/.pth/.ckpt)
and writes a workdir that `python -m vot_jax evaluate --workdir W --subset S2` evaluates like
a trained run. The name mapping itself is `vot_jax.models.import_torch`; this module holds
the edges (files in, a run dir out), so the model package stays free of file formats.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vot_jax import checkpoint
from vot_jax.config import PRESETS, TrainConfig
from vot_jax.models import VOT, create_model
from vot_jax.models.import_torch import IMPORT_VARIANTS, import_torch
from vot_jax.rundir import RunDir


def load_state_dict(path: str) -> dict[str, np.ndarray]:
  """A state_dict from `.npz` (numpy only) or a torch file (.pt/.pth/.ckpt, needs torch)."""
  if path.endswith(".npz"):
    with np.load(path, allow_pickle=False) as f:
      return {k: f[k] for k in f.files}
  try:
    import torch
  except ImportError:
    raise ValueError(f"{path}: reading a torch file needs torch; convert it to .npz with "
                     "np.savez(out, **{k: v.numpy() for k, v in state_dict.items()})") from None
  state = torch.load(path, map_location="cpu", weights_only=True)
  if not isinstance(state, Mapping):
    raise ValueError(f"{path}: expected a state_dict (a mapping of names to tensors)")
  return {k: v.detach().cpu().numpy() for k, v in state.items()}


def _sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def write_workdir(workdir: str, model: VOT, variables: Any, *, preset: str, subset: str,
                  source: str, overwrite: bool = False) -> None:
  """A finished-run workdir (config.json, variables/) holding imported weights."""
  run = RunDir(workdir)
  preset_model = create_model(model.variant, preset)
  if preset_model != model:
    raise ValueError(f"the {preset} preset's {model.variant} is not the model these weights "
                     f"were imported into, so an evaluation of {workdir} would build another "
                     "model; import at the preset of the weights' sizes (paper: the reference's "
                     "own)")
  if run.holds_a_run() and not overwrite:
    raise ValueError(f"{workdir} already holds a run; use another --workdir or --overwrite")
  config = TrainConfig(workdir=workdir, variant=model.variant, preset=preset, subset=subset,
                       precision="float32", overwrite=overwrite)
  checkpoint.save_variables(run.variables_dir, variables)
  run.write_config(config, imported_from={"state_dict": os.path.abspath(source),
                                          "sha256": _sha256(source)})


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m vot_jax import-torch",
    description="Import a state_dict of the authors' PyTorch VOT into a workdir that "
    "`python -m vot_jax evaluate --workdir W --subset S` evaluates like a trained run.")
  parser.add_argument("state_dict", help=".npz of the reference's state_dict (or .pt with torch)")
  parser.add_argument("--variant", required=True, choices=sorted(IMPORT_VARIANTS),
                      help="the reference architecture (maxvit2 imports as maxvit2_ref)")
  parser.add_argument("--subset", required=True,
                      help="the sub-dataset the weights were trained on (recorded as trained_on)")
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--preset", default="paper", choices=PRESETS,
                      help="the sizes of the model (the reference's own are paper)")
  parser.add_argument("--overwrite", action="store_true", help="replace a run in --workdir")
  args = parser.parse_args(argv)
  try:
    model, variables = import_torch(args.variant, load_state_dict(args.state_dict), args.preset)
    write_workdir(args.workdir, model, variables, preset=args.preset, subset=args.subset,
                  source=args.state_dict, overwrite=args.overwrite)
  except (FileNotFoundError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(json.dumps({"workdir": args.workdir, "variant": model.variant, "subset": args.subset}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
