"""Causal temporal transformer over the learned tokens of every frame.

Tokens of frame t attend to all tokens of frames <= t (the same frame included). Attention is
multi-query: `heads` query heads share one key/value head, as the reference.
"""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from vot_jax.models.layers import Dense, Dropout, Dtype, FeedForward, LayerNorm, attention


@dataclasses.dataclass(frozen=True)
class TemporalConfig:
  """Defaults are the reference's: depth 2, 8 query heads of 64, MLP x4, no dropout."""

  depth: int = 2
  heads: int = 8
  dim_head: int = 64
  ff_mult: int = 4
  dropout: float = 0.0

  def __post_init__(self):
    if min(self.depth, self.heads, self.dim_head, self.ff_mult) < 1:
      raise ValueError(f"TemporalConfig: sizes must be positive, got {self}")


def frame_causal_mask(frames: int, tokens_per_frame: int) -> jax.Array:
  """(frames*n, frames*n) bool: token i may attend to token j iff frame(j) <= frame(i)."""
  frame = jnp.arange(frames * tokens_per_frame) // tokens_per_frame
  return frame[None, :] <= frame[:, None]


class MultiQueryAttention(nn.Module):
  """Pre-norm multi-query attention.

  As the reference, queries come from the normed input while keys and values are projected
  from the un-normed residual stream.
  """

  heads: int = 8
  dim_head: int = 64
  dropout: float = 0.0
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, mask: jax.Array, *, train: bool = False) -> jax.Array:
    b, length, dim = x.shape
    inner = self.heads * self.dim_head
    kw = {"dtype": self.dtype, "param_dtype": self.param_dtype}
    q = Dense(inner, use_bias=False, name="q", **kw)(
      LayerNorm(use_bias=False, name="norm", **kw)(x)
    )
    kv = Dense(2 * self.dim_head, use_bias=False, name="kv", **kw)(x)
    q = q.reshape(b, length, self.heads, self.dim_head)
    k, v = jnp.split(kv.reshape(b, length, 1, 2 * self.dim_head), 2, axis=-1)
    out = attention(
      q,
      k,
      v,
      mask=mask[None, None],
      dropout_rate=self.dropout,
      deterministic=not train,
      dropout_rng=self.make_rng("dropout") if train and self.dropout else None,
    )
    out = Dense(dim, use_bias=False, name="out", **kw)(out.reshape(b, length, inner))
    return Dropout(self.dropout, deterministic=not train)(out)


class TemporalTransformer(nn.Module):
  """(B, T, n, D) tokens (frame embedding already added) -> (B, T, n, D), frame-causal."""

  config: TemporalConfig
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool = False) -> jax.Array:
    b, frames, n, dim = x.shape
    c = self.config
    kw = {"dtype": self.dtype, "param_dtype": self.param_dtype, "dropout": c.dropout}
    mask = frame_causal_mask(frames, n)
    x = x.reshape(b, frames * n, dim)
    for i in range(c.depth):
      x = x + MultiQueryAttention(c.heads, c.dim_head, name=f"layer{i}_attention", **kw)(
        x, mask, train=train
      )
      x = x + FeedForward(c.ff_mult, name=f"layer{i}_mlp", **kw)(x, train=train)
    return x.reshape(b, frames, n, dim)
