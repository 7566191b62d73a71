"""Why jax.checkpoint alone saves no memory in XLA CPU's plan, on a toy: a chain of blocks.

    .venv/bin/python bench/remat_cpu.py [--blocks 8] [--layers 4] [--rows 4096] [--width 512]

The gradient of `blocks` blocks of `layers` tanh(x @ W) layers, compiled three ways, and
each program's temporary bytes from `memory_analysis()`:

- plain: the backward pass reads every layer's stored activation;
- jax.checkpoint per block (what `nn.remat` does, and `remat_blocks` did until 2026-12-15):
  each block is recomputed from its input in the backward pass;
- the same recomputation in a custom VJP whose backward adds 0 * one element of the
  cotangent to the saved input first, so that the recomputation cannot start before the
  block's cotangent exists (what `layers.rematerialised`, and so `remat_blocks`, does).

It also prints how many optimisation barriers (jax.checkpoint's guard against CSE) each
program has before and after XLA's optimisation, and checks that the gradients are equal.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from machine import cpu_description

MB = 1e6


def block(x: jax.Array, weights: list[jax.Array]) -> jax.Array:
  for w in weights:
    x = jnp.tanh(x @ w)
  return x


@jax.custom_vjp
def tied_block(x: jax.Array, weights: list[jax.Array]) -> jax.Array:
  return block(x, weights)


def _tied_fwd(x, weights):
  return block(x, weights), (x, weights)


def _tied_bwd(saved, g):
  x, weights = saved
  # A data dependency on the cotangent: XLA may schedule the recomputation no earlier.
  x = x + 0.0 * g.reshape(-1)[0]
  _, vjp = jax.vjp(block, x, weights)
  return vjp(g)


tied_block.defvjp(_tied_fwd, _tied_bwd)

KINDS = {"plain": block, "jax.checkpoint": jax.checkpoint(block), "cotangent-tied": tied_block}


def loss(kind: str, params: list[list[jax.Array]], x: jax.Array) -> jax.Array:
  for weights in params:
    x = KINDS[kind](x, weights)
  return jnp.sum(x**2)


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--blocks", type=int, default=8)
  parser.add_argument("--layers", type=int, default=4)
  parser.add_argument("--rows", type=int, default=4096)
  parser.add_argument("--width", type=int, default=512)
  args = parser.parse_args(argv)
  rng = np.random.default_rng(0)
  params = [[jnp.asarray(rng.normal(0, args.width**-0.5, (args.width, args.width)), jnp.float32)
             for _ in range(args.layers)] for _ in range(args.blocks)]
  x = jnp.asarray(rng.normal(size=(args.rows, args.width)), jnp.float32)
  activation = args.rows * args.width * 4 / MB
  print(f"{cpu_description()}; jax {jax.__version__} on {jax.devices()[0].platform}")
  print(f"{args.blocks} blocks x {args.layers} layers of tanh(x @ W), x {args.rows} x "
        f"{args.width} float32 ({activation:.1f} MB per activation)")
  print(f"stored activations: plain {args.blocks * args.layers * activation:.1f} MB; "
        f"block inputs + one block {(args.blocks + args.layers) * activation:.1f} MB")
  print("| program | temporary MB | x plain | optimisation barriers before, after XLA |")
  print("|---|---|---|---|")
  grads, plain_mb = {}, None
  for kind in KINDS:
    grad = jax.jit(jax.grad(lambda p, x, kind=kind: loss(kind, p, x)))
    lowered = grad.lower(params, x)
    compiled = lowered.compile()
    temp = compiled.memory_analysis().temp_size_in_bytes / MB
    plain_mb = plain_mb or temp
    before = lowered.as_text().count("optimization_barrier")
    after = compiled.as_text().count("opt-barrier")
    print(f"| {kind} | {temp:.1f} | {temp / plain_mb:.2f} | {before}, {after} |")
    grads[kind] = compiled(params, x)
  for kind in KINDS:
    for a, b in zip(jax.tree.leaves(grads["plain"]), jax.tree.leaves(grads[kind]), strict=True):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  print("gradients: equal within 1e-5 for the three programs")
  return 0


if __name__ == "__main__":
  sys.exit(main())
