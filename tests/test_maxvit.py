"""MaxViT encoder: convolutions, MBConv batch norm, block/grid attention locality."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.ad_checkpoint import print_saved_residuals

from vot_jax.models.layers import block_partition, grid_merge
from vot_jax.models.maxvit import (
  Conv,
  MaxViT,
  MaxViTAttention,
  MaxViTConfig,
  MBConv,
  PartitionAttention,
  depthwise_conv,
)


def dependencies(module: nn.Module, shape: tuple[int, ...]) -> np.ndarray:
  """(H*W, H*W) bool: output pixel p depends on input pixel q (exact zero Jacobian otherwise)."""
  x = jax.random.normal(jax.random.key(0), shape)
  variables = jax.jit(module.init)(jax.random.key(1), x)
  jac = jax.jit(jax.jacrev(lambda x: module.apply(variables, x)))(x)
  h, w = shape[1:3]
  jac = jnp.abs(jac[0]).reshape(h * w, -1, *shape)[:, :, 0]
  return np.asarray(jac.reshape(h * w, -1, h * w, shape[-1]).max(axis=(1, 3)) > 0)


def _same(fn, h, w):
  cells = [(i, j) for i in range(h) for j in range(w)]
  return np.array([[fn(p) == fn(q) for q in cells] for p in cells])


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("size", [1, 2, 7, 8])
def test_depthwise_conv_matches_grouped_convolution_in_value_and_gradient(stride, size):
  x = jax.random.normal(jax.random.key(0), (2, size, size, 5))
  k = jax.random.normal(jax.random.key(1), (3, 3, 1, 5))

  def grouped(x, k):
    return jax.lax.conv_general_dilated(
      x,
      k,
      (stride, stride),
      ((1, 1), (1, 1)),
      dimension_numbers=("NHWC", "HWIO", "NHWC"),
      feature_group_count=5,
    )

  def mine(x, k):
    return depthwise_conv(x, k, stride)

  np.testing.assert_allclose(jax.jit(mine)(x, k), grouped(x, k), rtol=1e-5, atol=1e-5)
  r = jax.random.normal(jax.random.key(2), grouped(x, k).shape)

  def gradient(conv):
    return jax.jit(jax.grad(lambda x, k: jnp.sum(jnp.sin(conv(x, k)) * r), argnums=(0, 1)))(x, k)

  for got, want in zip(gradient(mine), gradient(grouped), strict=True):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("stride", [1, 2])
def test_depthwise_conv_gradient_saves_only_its_input_and_kernel(stride, capsys):
  x, k = jnp.ones((2, 8, 8, 4)), jnp.ones((3, 3, 1, 4))
  print_saved_residuals(lambda x, k: depthwise_conv(x, k, stride), x, k)
  saved = capsys.readouterr().out.splitlines()
  assert saved == ["f32[2,8,8,4] from the argument x", "f32[3,3,1,4] from the argument k"]


def test_mbconv_gradient_does_not_write_out_the_depthwise_windows():
  # Written out, the nine windows of the 3x3 depthwise convolution are nine more copies of
  # the expanded map: measured 18.3 maps of temporaries with them, 13.5-13.9 without (12.5
  # since the GELU keeps only its input).
  mbconv = MBConv(8, downsample=False)
  x = jax.random.normal(jax.random.key(0), (2, 16, 16, 8))
  variables = mbconv.init(jax.random.key(1), x)

  def loss(params, x):
    y, _ = mbconv.apply({**variables, "params": params}, x, train=True, mutable=["batch_stats"])
    return jnp.sum(y**2)

  compiled = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(variables["params"], x).compile()
  expanded_map = x.size * mbconv.expansion * 4
  assert compiled.memory_analysis().temp_size_in_bytes < 16 * expanded_map


@pytest.mark.parametrize("stride", [1, 2])
def test_conv_matches_convolution_in_value_and_gradient(stride):
  x = jax.random.normal(jax.random.key(0), (2, 9, 9, 5))
  conv = Conv(6, 3, stride)
  variables = conv.init(jax.random.key(1), x)

  def want(variables, x):
    p = variables["params"]
    y = jax.lax.conv_general_dilated(x, p["kernel"], (stride, stride), ((1, 1), (1, 1)),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["bias"]

  def loss(fn, variables, x):
    return jnp.sum(jnp.sin(fn(variables, x)))

  np.testing.assert_allclose(jax.jit(conv.apply)(variables, x), want(variables, x),
                             rtol=1e-5, atol=1e-5)
  got = jax.jit(jax.grad(lambda v, x: loss(conv.apply, v, x), argnums=(0, 1)))(variables, x)
  ref = jax.grad(lambda v, x: loss(want, v, x), argnums=(0, 1))(variables, x)
  for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
    np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-4)


def test_conv_is_a_convolution_off_cpu():
  # The im2col matmul is for XLA:CPU; on a GPU it would hold k*k copies of the input.
  x = jnp.ones((1, 8, 8, 3))
  conv = Conv(4, 3)
  variables = conv.init(jax.random.key(0), x)
  lowered = jax.jit(conv.apply).trace(variables, x).lower(lowering_platforms=("cuda",))
  assert "stablehlo.convolution" in lowered.as_text()


def test_block_attention_stays_in_its_window():
  h, w, win = 8, 12, 4
  deps = dependencies(PartitionAttention("block", win, dim_head=4), (1, h, w, 8))
  np.testing.assert_array_equal(deps, _same(lambda p: (p[0] // win, p[1] // win), h, w))


def test_grid_attention_stays_in_its_grid_group():
  h, w, g = 8, 12, 4
  deps = dependencies(PartitionAttention("grid", g, dim_head=4), (1, h, w, 8))
  np.testing.assert_array_equal(deps, _same(lambda p: (p[0] % (h // g), p[1] % (w // g)), h, w))


def test_maxvit2_second_attention_is_merged_back_into_the_same_windows():
  # Block attention twice must keep every window local; merging the second one back with
  # the grid pattern (as the reference does) would mix windows.
  h, w, win = 8, 8, 2
  config = MaxViTConfig(dims=(8,), depths=(1,), dim_head=4, window=win, second_attention="block")
  deps = dependencies(MaxViTAttention(config), (1, h, w, 8))
  np.testing.assert_array_equal(deps, _same(lambda p: (p[0] // win, p[1] // win), h, w))


def test_reference_maxvit2_merge_permutes_the_corrected_output():
  # The reference's MaxViT-2 computes the same windows and merges them back with the grid
  # pattern: its output is the corrected one, block-partitioned and grid-merged.
  h, w, win = 8, 8, 2
  fixed = MaxViTConfig(dims=(8,), depths=(1,), dim_head=4, window=win, second_attention="block")
  ref = MaxViTConfig(**{**fixed.__dict__, "second_merge": "grid"})
  x = jax.random.normal(jax.random.key(0), (2, h, w, 8))
  variables = jax.jit(MaxViTAttention(fixed).init)(jax.random.key(1), x)
  want = grid_merge(block_partition(MaxViTAttention(fixed).apply(variables, x), win))
  got = MaxViTAttention(ref).apply(variables, x)
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
  assert float(jnp.abs(got - MaxViTAttention(fixed).apply(variables, x)).max()) > 1e-3
  with pytest.raises(ValueError, match="second_merge"):
    MaxViTConfig(second_merge="diagonal")


def test_maxvit_block_then_grid_reaches_the_blocks_of_the_grid_group():
  h, w, win = 8, 8, 2
  config = MaxViTConfig(dims=(8,), depths=(1,), dim_head=4, window=win)
  deps = dependencies(MaxViTAttention(config), (1, h, w, 8))
  cells = [(i, j) for i in range(h) for j in range(w)]
  group = lambda p: (p[0] % (h // win), p[1] % (w // win))  # noqa: E731
  block = lambda p: (p[0] // win, p[1] // win)  # noqa: E731
  want = np.array(
    [
      [any(group(r) == group(p) and block(r) == block(q) for r in cells) for q in cells]
      for p in cells
    ]
  )
  np.testing.assert_array_equal(deps, want)


def test_mbconv_batch_norm_uses_batch_statistics_only_in_training():
  mb = MBConv(8, downsample=True)
  x = jax.random.normal(jax.random.key(0), (4, 8, 8, 4)) * 3 + 1
  variables = jax.jit(mb.init)(jax.random.key(1), x)
  assert set(variables) == {"params", "batch_stats"}
  train = jax.jit(lambda v, x: mb.apply(v, x, train=True, mutable=["batch_stats"]))
  evaluate = jax.jit(mb.apply)
  out, updates = train(variables, x)
  assert out.shape == (4, 4, 4, 8)
  changed = jax.tree.map(
    lambda a, b: bool(jnp.any(a != b)), updates["batch_stats"], variables["batch_stats"]
  )
  assert all(jax.tree.leaves(changed))
  # Eval: each image alone gives the same result as in a batch; training mixes the batch.
  eval_all = evaluate(variables, x)
  np.testing.assert_allclose(evaluate(variables, x[:1]), eval_all[:1], rtol=1e-5, atol=1e-5)
  train_one, _ = train(variables, x[:1])
  assert float(jnp.abs(train_one - out[:1]).max()) > 1e-3


def test_batch_norm_running_statistics_follow_torch():
  # torch: running = 0.9 * running + 0.1 * batch, the variance UNBIASED (ddof=1) over the
  # n = N*H*W values of each channel. Small maps make n/(n-1) large enough to see.
  mb = MBConv(8, downsample=True)
  x = jax.random.normal(jax.random.key(0), (2, 8, 8, 4)) * 3 + 1
  variables = mb.init(jax.random.key(1), x)

  @jax.jit
  def step(variables, x):
    inputs = {}

    def record(next_fun, args, kwargs, context):
      if context.method_name == "__call__" and (context.module.name or "").endswith("_bn"):
        # The map the BatchNorm normalises: its input plus the preceding layer's bias.
        inputs[context.module.name] = args[0] + args[1]
      return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
      _, updates = mb.apply(variables, x, train=True, mutable=["batch_stats"])
    return updates["batch_stats"], inputs

  stats, inputs = step(variables, x)
  assert sorted(inputs) == ["depthwise_bn", "expand_bn", "project_bn"]
  for name, y in inputs.items():
    y = np.asarray(y, np.float64)
    assert y.shape[:3] == ((2, 8, 8) if name == "expand_bn" else (2, 4, 4))
    np.testing.assert_allclose(stats[name]["mean"], 0.1 * y.mean((0, 1, 2)), rtol=1e-4, atol=1e-5)
    want_var = 0.9 * 1.0 + 0.1 * y.var((0, 1, 2), ddof=1)
    np.testing.assert_allclose(stats[name]["var"], want_var, rtol=1e-5)


@pytest.mark.parametrize("train", [True, False])
def test_batch_norm_shift_is_a_bias_added_first(train):
  # MBConv hands each layer's bias to the next BatchNorm instead of adding it to the map.
  from vot_jax.models.maxvit import BatchNorm

  x = jax.random.normal(jax.random.key(0), (3, 4, 4, 5)) * 2 + 1
  shift = jax.random.normal(jax.random.key(1), (5,)) * 3
  bn = BatchNorm(use_running_average=not train)
  variables = bn.init(jax.random.key(2), x)
  variables = {**variables, "batch_stats": {"mean": jnp.full((5,), 0.5), "var": jnp.full((5,), 2.0)}}
  run = lambda *a: bn.apply(variables, *a, mutable=["batch_stats"])  # noqa: E731
  (got, got_stats), (want, want_stats) = run(x, shift), run(x + shift)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  for g, w in zip(jax.tree.leaves(got_stats), jax.tree.leaves(want_stats), strict=True):
    np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-6)
  if train:  # the bias cancels out of the normalised map: its gradient is zero
    grad = jax.grad(lambda b: jnp.sum(jnp.sin(run(x, b)[0])))(shift)
    np.testing.assert_array_equal(grad, np.zeros(5))


def test_batch_norm_normalises_with_the_biased_batch_variance():
  from vot_jax.models.maxvit import BatchNorm

  x = jax.random.normal(jax.random.key(0), (3, 2, 2, 4)) * 5 + 2
  bn = BatchNorm(use_running_average=False)
  variables = bn.init(jax.random.key(1), x)
  assert jax.tree.map(jnp.shape, variables) == {
    "params": {"scale": (4,), "bias": (4,)},
    "batch_stats": {"mean": (4,), "var": (4,)},
  }
  out, _ = bn.apply(variables, x, mutable=["batch_stats"])
  xs = np.asarray(x, np.float64)
  want = (xs - xs.mean((0, 1, 2))) / np.sqrt(xs.var((0, 1, 2)) + 1e-5)
  np.testing.assert_allclose(out, want, rtol=1e-4, atol=1e-5)
  with pytest.raises(ValueError, match="more than 1 value per channel"):
    bn.init(jax.random.key(1), x[:1, :1, :1])


def test_maxvit_encoder_shape_and_bad_sizes():
  config = MaxViTConfig(stem_dim=8, dims=(8, 16), depths=(1, 2), dim_head=4, window=2)
  x = jnp.zeros((3, 32, 32, 3))
  variables = jax.eval_shape(MaxViT(config).init, jax.random.key(0), x)
  out = jax.eval_shape(MaxViT(config).apply, variables, x)
  assert out.shape == (3, 4, 4, 16)
  config.check_image_size(32)
  with pytest.raises(ValueError, match="window 2"):
    config.check_image_size(40)
  with pytest.raises(ValueError, match="multiples of 4"):
    MaxViTConfig(dims=(6,), depths=(1,), dim_head=4)
