"""The authors' PyTorch VOT weights in this project's models, and back.

`import_torch(variant, state_dict)` takes a state_dict of the reference code
(`cloudgripper/cloudgripper-push-1k`, `VTN(MaxViT)`, `VTN_MaxViT_v2(MaxViT_v2)` or
`VTN_Swin(SwinTransformer)` with train.py's arguments) as a mapping from its parameter names
to numpy arrays, and returns this project's model and variables computing the same function,
in this project's conventions:

- input RGB (the reference trained on OpenCV's BGR frames): the first convolution's input
  channels are flipped;
- output (12, 16) rows x columns (the reference reads its 192 outputs as 16 x 12, columns
  first): the head's outputs are permuted, so the output is the reference's transposed;
- torch OIHW convolution kernels and (out, in) Linear weights become flax HWIO / (in, out);
  Swin's patch merging (unfold + Linear) becomes a stride-f convolution;
- Swin's relative-position table is indexed by c_j - c_i in the reference and c_i - c_j
  here: it is flipped on both axes (MaxViT's already uses c_i - c_j);
- multi-query K/V stay one Linear(dim -> 2 x dim_head), keys first, as here;
- TokenLearner's two grouped 1x1 convolutions (one group per output token) become one
  small MLP per token.

Every parameter and BatchNorm statistic is imported. What the models here have no place for
is checked instead: `num_batches_tracked` (a non-negative count), the reference LayerNorm's
fixed-zero `beta` buffers (must be zero), Swin's stored shifted-window masks (must equal the
masks this project computes) and the backbone's unused ImageNet head (shapes only). Unknown
keys, missing keys and wrong shapes are reported together, each by name. A `module.` prefix
on every key (a state_dict saved from DistributedDataParallel, as train.py does) is dropped.

"maxvit2" state_dicts import into `maxvit2_ref`: the reference's MaxViT-2 merges its second
attention back with the grid pattern, and its weights only compute what they were trained
for with that merge (see maxvit.py).

`export_torch(model, variables)` is the inverse: this project's variables under the
reference's names and layouts (ImageNet head zero, counts zero, masks and zero buffers as
the reference creates them), loadable with the reference's `load_state_dict(strict=True)`.

The command line (reading state_dict files, writing a workdir) is `vot_jax.import_torch_cli`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vot_jax.models.maxvit import MaxViTConfig
from vot_jax.models.swin import SwinConfig, shifted_window_mask
from vot_jax.models.vot import GRID, VOT, abstract_variables, create_model

# Reference architecture names (train.py's --vit_architecture) and project ones -> the
# project variant that computes what the reference computes.
IMPORT_VARIANTS = {
  "maxvit": "maxvit",
  "maxvit2": "maxvit2_ref",
  "maxvit_2": "maxvit2_ref",
  "maxvit2_ref": "maxvit2_ref",
  "swin": "swin",
}
IMAGENET_CLASSES = 1000  # the backbones' unused classifier, as train.py builds them
_DDP_PREFIX = "module."

Array = np.ndarray
Transform = Callable[[Array], Array]


@dataclasses.dataclass(frozen=True)
class _Param:
  """One reference tensor <-> one project leaf ("params"/"batch_stats", module..., name)."""

  ref: str
  path: tuple[str, ...]
  to_project: Transform
  to_reference: Transform


@dataclasses.dataclass(frozen=True)
class _Checked:
  """A reference tensor with no project counterpart: checked on import, `value` on export."""

  ref: str
  value: Array
  problem: Callable[[Array], str | None]  # why the tensor is not acceptable, or None


def _identity(x: Array) -> Array:
  return x


# (to_project, to_reference) pairs, one per layout change.
_SAME = (_identity, _identity)
_LINEAR = (lambda w: w.T, lambda k: k.T)  # torch (out, in) <-> flax (in, out)
_CONV = (lambda w: w.transpose(2, 3, 1, 0), lambda k: k.transpose(3, 2, 0, 1))  # OIHW <-> HWIO
_CONV_BGR = (  # ... and the reference's BGR input channels <-> RGB
  lambda w: w[:, ::-1].transpose(2, 3, 1, 0),
  lambda k: k.transpose(3, 2, 0, 1)[:, ::-1],
)
_CONV1X1_AS_DENSE = (lambda w: w[:, :, 0, 0].T, lambda k: k.T[:, :, None, None])
_FLIP_2D = (lambda t: t[::-1, ::-1], lambda t: t[::-1, ::-1])  # c_j - c_i <-> c_i - c_j

# Project head output p = row * 16 + col reads reference output _HEAD_ORDER[p] = col * 12 + row.
_HEAD_ORDER = np.arange(GRID[0] * GRID[1]).reshape(GRID[1], GRID[0]).T.reshape(-1)
_HEAD_INVERSE = np.argsort(_HEAD_ORDER)
_HEAD_KERNEL = (lambda w: w[_HEAD_ORDER].T, lambda k: k.T[_HEAD_INVERSE])
_HEAD_BIAS = (lambda b: b[_HEAD_ORDER], lambda b: b[_HEAD_INVERSE])


def _patch_linear(factor: int, bgr: bool) -> tuple[Transform, Transform]:
  """Swin patch merging: Linear over unfold's (channel, kh, kw) features <-> HWIO kernel."""
  flip = slice(None, None, -1) if bgr else slice(None)

  def to_project(w: Array) -> Array:
    return w.reshape(w.shape[0], -1, factor, factor)[:, flip].transpose(2, 3, 1, 0)

  def to_reference(k: Array) -> Array:
    w = k.transpose(3, 2, 0, 1)[:, flip]
    return w.reshape(w.shape[0], -1)

  return to_project, to_reference


def _grouped(tokens: int) -> dict[str, tuple[Transform, Transform]]:
  """TokenLearner: grouped 1x1 convs (group g = output token g) <-> one MLP per token."""
  return {
    "w1": (
      lambda w: w[:, :, 0, 0].reshape(tokens, -1, w.shape[1]).transpose(0, 2, 1),
      lambda k: k.transpose(0, 2, 1).reshape(-1, k.shape[1])[:, :, None, None],
    ),
    "b1": (lambda b: b.reshape(tokens, -1), lambda b: b.reshape(-1)),
    "w2": (lambda w: w[:, :, 0, 0, None], lambda k: k[:, :, 0, None, None]),
    "b2": _SAME,
  }


def _param(ref: str, path: tuple[str, ...], transform: tuple[Transform, Transform]) -> _Param:
  return _Param(ref, path, *transform)


def _zero(ref: str, dim: int) -> _Checked:
  def problem(x: Array) -> str | None:
    return None if not np.any(x) else "a fixed-zero LayerNorm beta buffer must be all zero"

  return _Checked(ref, np.zeros(dim, np.float32), problem)


def _count(ref: str) -> _Checked:
  def problem(x: Array) -> str | None:
    ok = np.issubdtype(x.dtype, np.integer) and x.shape == () and int(x) >= 0
    return None if ok else "num_batches_tracked must be a non-negative integer count"

  return _Checked(ref, np.zeros((), np.int64), problem)


def _unused(ref: str, value: Array) -> _Checked:
  return _Checked(ref, value, lambda x: None)


def _linear(ref: str, path: tuple[str, ...], bias: bool = True) -> list[_Param]:
  out = [_param(f"{ref}.weight", (*path, "kernel"), _LINEAR)]
  return [*out, _param(f"{ref}.bias", (*path, "bias"), _SAME)] if bias else out


def _ref_layer_norm(ref: str, path: tuple[str, ...], dim: int) -> list[_Param | _Checked]:
  """The reference's own LayerNorm: learned gamma, fixed-zero beta buffer."""
  return [_param(f"{ref}.gamma", (*path, "scale"), _SAME), _zero(f"{ref}.beta", dim)]


def _torch_layer_norm(ref: str, path: tuple[str, ...]) -> list[_Param]:
  return [
    _param(f"{ref}.weight", (*path, "scale"), _SAME),
    _param(f"{ref}.bias", (*path, "bias"), _SAME),
  ]


def _batch_norm(ref: str, path: tuple[str, ...]) -> list[_Param | _Checked]:
  stats = ("batch_stats", *path[1:])
  return [
    _param(f"{ref}.weight", (*path, "scale"), _SAME),
    _param(f"{ref}.bias", (*path, "bias"), _SAME),
    _param(f"{ref}.running_mean", (*stats, "mean"), _SAME),
    _param(f"{ref}.running_var", (*stats, "var"), _SAME),
    _count(f"{ref}.num_batches_tracked"),
  ]


def _maxvit_rules(c: MaxViTConfig) -> list[_Param | _Checked]:
  enc = ("params", "encoder")
  rules: list[_Param | _Checked] = [
    _param("vit.conv_stem.0.weight", (*enc, "stem_0", "kernel"), _CONV_BGR),
    _param("vit.conv_stem.0.bias", (*enc, "stem_0", "bias"), _SAME),
    _param("vit.conv_stem.1.weight", (*enc, "stem_1", "kernel"), _CONV),
    _param("vit.conv_stem.1.bias", (*enc, "stem_1", "bias"), _SAME),
  ]
  layer = 0  # the reference numbers blocks through all stages
  for stage, (dim, depth) in enumerate(zip(c.dims, c.depths, strict=True)):
    for i in range(depth):
      block = (*enc, f"stage{stage}_block{i}")
      mb, ref = (*block, "mbconv"), f"vit.layers.{layer}"
      # Blocks after a stage's first keep their shape, so MBConvResidual wraps them (".fn").
      net = f"{ref}.0.fn" if i else f"{ref}.0"
      rules += [
        _param(f"{net}.0.weight", (*mb, "expand", "kernel"), _CONV1X1_AS_DENSE),
        _param(f"{net}.0.bias", (*mb, "expand", "bias"), _SAME),
        *_batch_norm(f"{net}.1", (*mb, "expand_bn")),
        _param(f"{net}.3.weight", (*mb, "depthwise", "kernel"), _CONV),
        _param(f"{net}.3.bias", (*mb, "depthwise", "bias"), _SAME),
        *_batch_norm(f"{net}.4", (*mb, "depthwise_bn")),
        _param(f"{net}.6.gate.1.weight", (*mb, "se", "reduce", "kernel"), _LINEAR),
        _param(f"{net}.6.gate.3.weight", (*mb, "se", "expand", "kernel"), _LINEAR),
        _param(f"{net}.7.weight", (*mb, "project", "kernel"), _CONV1X1_AS_DENSE),
        _param(f"{net}.7.bias", (*mb, "project", "bias"), _SAME),
        *_batch_norm(f"{net}.8", (*mb, "project_bn")),
      ]
      for index, name in ((2, "block"), (6, "second")):
        attn, mlp = f"{ref}.{index}.fn", f"{ref}.{index + 1}.fn"
        here = (*block, "attention", name)
        rules += [
          *_ref_layer_norm(f"{attn}.norm", (*here, "attention", "norm"), dim),
          *_linear(f"{attn}.to_qkv", (*here, "attention", "qkv"), bias=False),
          *_linear(f"{attn}.to_out.0", (*here, "attention", "out"), bias=False),
          _param(f"{attn}.rel_pos_bias.weight", (*here, "attention", "rel_pos_bias"), _SAME),
          *_ref_layer_norm(f"{mlp}.norm", (*here, "mlp", "norm"), dim),
          *_linear(f"{mlp}.net.0", (*here, "mlp", "fc1")),
          *_linear(f"{mlp}.net.3", (*here, "mlp", "fc2")),
        ]
      layer += 1
  d = c.out_dim
  return [
    *rules,
    _unused("vit.mlp_head.1.gamma", np.ones(d, np.float32)),
    _zero("vit.mlp_head.1.beta", d),
    _unused("vit.mlp_head.2.weight", np.zeros((IMAGENET_CLASSES, d), np.float32)),
    _unused("vit.mlp_head.2.bias", np.zeros(IMAGENET_CLASSES, np.float32)),
  ]


def reference_shift_masks(window: int) -> tuple[Array, Array]:
  """The reference Swin's additive (w*w, w*w) masks, 0 or -inf: (upper_lower, left_right).

  It adds upper_lower to the windows of the last row and left_right to those of the last
  column of the cyclically shifted map: tokens from opposite edges of the image must not
  attend to each other.
  """
  d, n = window // 2, window * window
  upper_lower = np.zeros((n, n), np.float32)
  upper_lower[-d * window :, : -d * window] = -np.inf
  upper_lower[: -d * window, -d * window :] = -np.inf
  left_right = np.zeros((window, window, window, window), np.float32)
  left_right[:, -d:, :, :-d] = -np.inf
  left_right[:, :-d, :, -d:] = -np.inf
  return upper_lower, left_right.reshape(n, n)


def shift_masks_as_windows(upper_lower: Array, left_right: Array, size: int, window: int) -> Array:
  """(nWindows, w*w, w*w) bool: where the reference lets two tokens attend, on a size x size
  map, in `block_partition` order (comparable with `swin.shifted_window_mask`)."""
  rows = size // window
  additive = np.zeros((rows, rows, *upper_lower.shape), np.float32)
  additive[-1] += upper_lower
  additive[:, -1] += left_right
  return np.isfinite(additive.reshape(rows * rows, *upper_lower.shape))


def _shift_mask(ref: str, value: Array, which: int, size: int, window: int) -> _Checked:
  want = shifted_window_mask(size, size, window, window // 2)

  def problem(x: Array) -> str | None:
    if not np.all((x == 0) | (x == -np.inf)):
      return "a shifted-window mask holds only 0 and -inf"
    pair = list(reference_shift_masks(window))
    pair[which] = x
    if not np.array_equal(shift_masks_as_windows(*pair, size, window), want):
      return "differs from the shifted-window mask this project computes"
    return None

  return _Checked(ref, value, problem)


def _swin_rules(c: SwinConfig, image_size: int) -> list[_Param | _Checked]:
  enc = ("params", "encoder")
  rules: list[_Param | _Checked] = []
  masks = reference_shift_masks(c.window)
  size, dim_in = image_size, 3
  for stage, (dim, depth, factor) in enumerate(zip(c.dims, c.depths, c.downscaling, strict=True)):
    ref, size = f"vit.stage{stage + 1}", size // factor
    patch = (*enc, f"stage{stage}_patch_merge")
    rules += [
      _param(f"{ref}.patch_partition.linear.weight", (*patch, "kernel"),
             _patch_linear(factor, bgr=stage == 0)),
      _param(f"{ref}.patch_partition.linear.bias", (*patch, "bias"), _SAME),
    ]
    for i in range(depth):
      block, b = (*enc, f"stage{stage}_block{i}"), f"{ref}.layers.{i // 2}.{i % 2}"
      attn, mlp = f"{b}.attention_block.fn", f"{b}.mlp_block.fn"
      rules += [
        *_torch_layer_norm(f"{attn}.norm", (*block, "norm")),
        *_linear(f"{attn}.fn.to_qkv", (*block, "attention", "qkv"), bias=False),
        *_linear(f"{attn}.fn.to_out", (*block, "attention", "out")),
        _param(f"{attn}.fn.pos_embedding", (*block, "attention", "rel_pos_bias"), _FLIP_2D),
        *_torch_layer_norm(f"{mlp}.norm", (*block, "mlp", "norm")),
        *_linear(f"{mlp}.fn.net.0", (*block, "mlp", "fc1")),
        *_linear(f"{mlp}.fn.net.2", (*block, "mlp", "fc2")),
      ]
      if i % 2:
        rules += [
          _shift_mask(f"{attn}.fn.upper_lower_mask", masks[0], 0, size, c.window),
          _shift_mask(f"{attn}.fn.left_right_mask", masks[1], 1, size, c.window),
        ]
    dim_in = dim
  return [
    *rules,
    _unused("vit.mlp_head.0.weight", np.ones(dim_in, np.float32)),
    _unused("vit.mlp_head.0.bias", np.zeros(dim_in, np.float32)),
    _unused("vit.mlp_head.1.weight", np.zeros((IMAGENET_CLASSES, dim_in), np.float32)),
    _unused("vit.mlp_head.1.bias", np.zeros(IMAGENET_CLASSES, np.float32)),
  ]


def _vtn_rules(model: VOT) -> list[_Param | _Checked]:
  d, tl = model.spatial.out_dim, _grouped(model.num_tokens)
  rules: list[_Param | _Checked] = [
    _param("token_learner.net.0.weight", ("params", "token_learner", "w1"), tl["w1"]),
    _param("token_learner.net.0.bias", ("params", "token_learner", "b1"), tl["b1"]),
    _param("token_learner.net.2.weight", ("params", "token_learner", "w2"), tl["w2"]),
    _param("token_learner.net.2.bias", ("params", "token_learner", "b2"), tl["b2"]),
  ]
  for i in range(model.temporal.depth):
    ref, here = f"transformer.layers.{i}", ("params", "transformer")
    attn, mlp = (*here, f"layer{i}_attention"), (*here, f"layer{i}_mlp")
    rules += [
      *_ref_layer_norm(f"{ref}.0.norm", (*attn, "norm"), d),
      *_linear(f"{ref}.0.to_q", (*attn, "q"), bias=False),
      *_linear(f"{ref}.0.to_kv", (*attn, "kv"), bias=False),
      *_linear(f"{ref}.0.to_out.0", (*attn, "out"), bias=False),
      *_ref_layer_norm(f"{ref}.1.norm", (*mlp, "norm"), d),
      *_linear(f"{ref}.1.net.0", (*mlp, "fc1")),
      *_linear(f"{ref}.1.net.3", (*mlp, "fc2")),
    ]
  return [
    *rules,
    *_ref_layer_norm("to_logits.0", ("params", "norm"), d),
    _param("to_logits.1.weight", ("params", "head", "kernel"), _HEAD_KERNEL),
    _param("to_logits.1.bias", ("params", "head", "bias"), _HEAD_BIAS),
  ]


def _rules(model: VOT) -> tuple[list[_Param], list[_Checked]]:
  if isinstance(model.spatial, MaxViTConfig):
    rules = _maxvit_rules(model.spatial)
  else:
    rules = _swin_rules(model.spatial, model.image_size)
  rules += _vtn_rules(model)
  return [r for r in rules if isinstance(r, _Param)], [r for r in rules if isinstance(r, _Checked)]


def _leaves(variables: Any) -> dict[tuple[str, ...], Any]:
  flat = jax.tree_util.tree_flatten_with_path(variables)[0]
  return {tuple(k.key for k in path): leaf for path, leaf in flat}


def _nest(leaves: Mapping[tuple[str, ...], Any]) -> dict[str, Any]:
  tree: dict[str, Any] = {}
  for path, leaf in leaves.items():
    node = tree
    for key in path[:-1]:
      node = node.setdefault(key, {})
    node[path[-1]] = leaf
  return tree


def _project_shapes(model: VOT, params: list[_Param]) -> dict[tuple[str, ...], Any]:
  """The model's variable shapes; fails loudly if the rules do not cover them one to one."""
  shapes = _leaves(abstract_variables(model))
  ours = {p.path for p in params}
  if ours != set(shapes):
    raise RuntimeError(
      f"import_torch({model.variant}): the name mapping does not cover the model; "
      f"unmapped {sorted(set(shapes) - ours)}, unknown {sorted(ours - set(shapes))}"
    )
  return shapes


def _reference_shapes(params: list[_Param], checked: list[_Checked],
                      shapes: Mapping[tuple[str, ...], Any]) -> dict[str, tuple[int, ...]]:
  out = {p.ref: p.to_reference(np.zeros(shapes[p.path].shape, np.float32)).shape for p in params}
  out.update({c.ref: c.value.shape for c in checked})
  return out


def reference_shapes(model: VOT) -> dict[str, tuple[int, ...]]:
  """The reference state_dict's names and shapes for a model of `model`'s sizes."""
  params, checked = _rules(model)
  return _reference_shapes(params, checked, _project_shapes(model, params))


def import_torch(
  variant: str, state_dict: Mapping[str, Any], preset: str = "paper", **overrides: Any
) -> tuple[VOT, dict[str, Any]]:
  """(model, variables) of this project computing what the reference's `state_dict` does.

  `variant`: "maxvit", "maxvit2" (imported as `maxvit2_ref`, see the module docstring) or
  "swin"; `preset` and `overrides` as `create_model` (the reference's own models are the
  "paper" preset). Raises ValueError naming every unknown, missing, misshapen or unacceptable
  entry of `state_dict`.
  """
  if variant not in IMPORT_VARIANTS:
    raise ValueError(f"import_torch: unknown variant {variant!r}; allowed: {list(IMPORT_VARIANTS)}")
  model = create_model(IMPORT_VARIANTS[variant], preset, **overrides)
  state = {k: np.asarray(v) for k, v in state_dict.items()}
  if state and all(k.startswith(_DDP_PREFIX) for k in state):
    state = {k[len(_DDP_PREFIX) :]: v for k, v in state.items()}
  params, checked = _rules(model)
  shapes = _project_shapes(model, params)
  want = _reference_shapes(params, checked, shapes)
  problems = [f"unknown key {k!r} {state[k].shape}" for k in sorted(set(state) - set(want))]
  problems += [f"missing key {k!r} {want[k]}" for k in want if k not in state]
  problems += [
    f"{k!r}: shape {state[k].shape}, expected {want[k]}"
    for k in want
    if k in state and state[k].shape != want[k]
  ]
  for c in checked:
    if c.ref in state and state[c.ref].shape == want[c.ref]:
      why = c.problem(state[c.ref])
      if why:
        problems.append(f"{c.ref!r}: {why}")
  if problems:
    raise ValueError(
      f"import_torch({variant}): the state_dict does not fit the reference's {variant} "
      f"({len(problems)} problems):\n  " + "\n  ".join(problems)
    )
  leaves = {
    p.path: np.ascontiguousarray(p.to_project(state[p.ref])).astype(shapes[p.path].dtype)
    for p in params
  }
  return model, jax.tree.map(jnp.asarray, _nest(leaves))


def export_torch(model: VOT, variables: Any) -> dict[str, Array]:
  """`variables` of `model` as the reference's state_dict (numpy arrays), inverse of
  `import_torch`. A corrected `maxvit2` exports under the same names, but the reference code
  runs those weights with its grid merge (only `maxvit2_ref` computes the same there)."""
  params, checked = _rules(model)
  shapes = _project_shapes(model, params)
  leaves = _leaves(variables)
  got = {k: v.shape for k, v in leaves.items()}
  if got != {k: v.shape for k, v in shapes.items()}:
    raise ValueError(f"export_torch({model.variant}): variables do not match the model's shapes")
  out = {p.ref: np.ascontiguousarray(p.to_reference(np.asarray(leaves[p.path]))) for p in params}
  out.update({c.ref: c.value.copy() for c in checked})
  return out


def random_variables(model: VOT, seed: int) -> dict[str, Any]:
  """Variables of `model` drawn with numpy only (the same on every machine and jax version),
  at torch-like scales: kernels U(+-1/sqrt(fan_in)), BatchNorm means N(0, 0.5) and variances
  U(0.5, 2), norm scales U(0.5, 1.5), biases N(0, 0.1), relative-position tables N(0, 1).
  For parity checks against the reference, where every parameter and statistic must matter."""
  shapes = _leaves(abstract_variables(model))
  leaves = {}
  for i, (path, leaf) in enumerate(sorted(shapes.items())):
    rng, shape, name = np.random.default_rng([seed, i]), leaf.shape, path[-1]
    if name == "var":
      x = rng.uniform(0.5, 2.0, shape)
    elif name == "mean":
      x = rng.normal(0.0, 0.5, shape)
    elif name == "scale":
      x = rng.uniform(0.5, 1.5, shape)
    elif name == "rel_pos_bias":
      x = rng.normal(0.0, 1.0, shape)
    elif len(shape) == 1:  # biases
      x = rng.normal(0.0, 0.1, shape)
    else:  # kernels: (in, out), HWIO, or TokenLearner's (tokens, in, out)
      fan_in = shape[-2] if len(shape) == 3 else int(np.prod(shape[:-1]))
      x = rng.uniform(-1.0, 1.0, shape) / np.sqrt(fan_in)
    leaves[path] = jnp.asarray(x.astype(leaf.dtype))
  return _nest(leaves)
