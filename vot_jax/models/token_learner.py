"""TokenLearner (v1.1): a per-token MLP scores each position for each output token; each
output token is the spatial mean of the features weighted by its (unnormalised) scores."""

import flax.linen as nn
import jax
import jax.numpy as jnp

from vot_jax.models.layers import Dtype, gelu, gradient_fence, torch_bias_init


def _grouped_kernel_init(fan_in_axis: int) -> nn.initializers.Initializer:
  # PyTorch default for a grouped 1x1 conv: U(-1/sqrt(fan_in)), fan_in = channels per group.
  return nn.initializers.variance_scaling(
    1.0 / 3.0, "fan_in", "uniform", in_axis=fan_in_axis, out_axis=-1, batch_axis=(0,)
  )


@jax.custom_vjp
def per_token_hidden(x: jax.Array, w1: jax.Array) -> jax.Array:
  """(M, c) positions, (g, c, f) kernels -> (M, g, f): each token's first layer on every position.

  One (M, c) x (c, g f) product each way. For the kernel's gradient, x^T (M c values) is copied
  out first behind an optimization barrier; from the einsum XLA:CPU instead transposed the (M, g
  f) cotangent, 16 times larger (Swin-T: 12288 x 1225), and its product took twice as long.
  The barrier, not `layers._in_own_buffer`: both keep the transpose out of the product, and
  the barrier's product was the faster, 195 against 216 ms at Swin-T's shape (bench/RESULTS.md,
  "TokenLearner's kernel gradient").
  """
  return _per_token_hidden_fwd(x, w1)[0]


def _per_token_hidden_fwd(x: jax.Array, w1: jax.Array) -> tuple[jax.Array, tuple]:
  g, c, f = w1.shape
  kernel = jnp.transpose(w1, (1, 0, 2)).reshape(c, g * f)
  return (x @ kernel).reshape(-1, g, f), (x, kernel)


def _per_token_hidden_bwd(res: tuple, d_hidden: jax.Array) -> tuple[jax.Array, jax.Array]:
  x, kernel = res
  m, g, f = d_hidden.shape
  d_hidden = d_hidden.reshape(m, g * f)
  d_kernel = jax.lax.optimization_barrier(x.T) @ d_hidden
  return d_hidden @ kernel.T, jnp.transpose(d_kernel.reshape(-1, g, f), (1, 0, 2))


per_token_hidden.defvjp(_per_token_hidden_fwd, _per_token_hidden_bwd)


class TokenLearner(nn.Module):
  """(N, h, w, C) -> (N, num_tokens, C).

  The reference computes the scores with two grouped 1x1 convolutions over the features
  repeated once per token (groups = num_tokens); here the same weights, one (C -> ff_mult*C
  -> 1) MLP per token, are applied without materialising the repeated input.
  """

  num_tokens: int = 8
  ff_mult: int = 2
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    n, h, w, c = x.shape
    g, f = self.num_tokens, self.ff_mult * c
    w1 = self.param("w1", _grouped_kernel_init(-2), (g, c, f), self.param_dtype)
    b1 = self.param("b1", torch_bias_init(c), (g, f), self.param_dtype)
    w2 = self.param("w2", _grouped_kernel_init(-2), (g, f, 1), self.param_dtype)
    b2 = self.param("b2", torch_bias_init(f), (g,), self.param_dtype)
    x = x.astype(self.dtype).reshape(n, h * w, c)
    hidden = per_token_hidden(x.reshape(n * h * w, c), w1.astype(self.dtype))
    hidden = hidden.reshape(n, h * w, g, f) + b1.astype(self.dtype)
    hidden = gradient_fence(hidden)
    hidden = gelu(hidden)
    # A product and a sum over the contiguous last axis: as an einsum (a batched matrix-vector
    # product over g) XLA:CPU first transposed the whole hidden map to (g, f, n*x).
    scores = jnp.sum(hidden * w2[..., 0].astype(self.dtype), axis=-1) + b2.astype(self.dtype)
    return jnp.einsum("nxc,nxg->ngc", x, scores) / (h * w)
