"""Attention layers. Parameter names mirror the PyTorch modules so the converter is a rename table."""

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax.models import precision, rope

# What a masked key adds to its logit: exp of it is 0, yet it is finite far below any real logit, so
# a sum with one stays finite and a row of masked keys gets uniform weights, never NaN.
MASKED_LOGIT = -1e30


def torch_linear_init():
  """PyTorch's default Linear weight init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as a Flax kernel init."""
  return nn.initializers.variance_scaling(1 / 3, "fan_in", "uniform")


# On CPU, the logits of all heads of a long sequence at once (16 heads of Pi3-large at 224x224:
# 4.4 MB) overflow the cache, and XLA:CPU's fused dot-softmax-dot over them runs far below its GEMM
# speed. Heads therefore go through in equal groups whose float32 logits fit in this many bytes:
# 4 groups of 4 on Pi3-large at 224x224 (the forward 1.15x faster), all heads at once on the small
# models. Smaller groups cost compile time (each group is its own kernels) and gained nothing more
# on Pi3-large; bench/RESULTS.md has the measurements.
CPU_LOGITS_GROUP_BYTES = 2 ** 21


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array,
                          key_mask: jax.Array | None = None) -> jax.Array:
  """softmax(q k^T / sqrt(d)) v for q (..., heads, Tq, d) and k, v (..., heads, Tk, d).

  Head-major, so both products are plain batched matmuls (on CPU about 2x faster than
  `jax.nn.dot_product_attention`'s token-major einsum layout, bench/RESULTS.md).
  key_mask: bool, broadcastable to (..., Tk); False keys get exactly zero weight (their values must
  still be finite: 0 * NaN is NaN). Logits and softmax are float32 whatever the compute dtype.
  On CPU the heads run in groups of at most CPU_LOGITS_GROUP_BYTES of logits; elsewhere, together.
  """
  heads = q.shape[-3]
  head_bytes = 4 * math.prod(q.shape[:-3]) * q.shape[-2] * k.shape[-2]  # one head's logits
  fit = max(1, CPU_LOGITS_GROUP_BYTES // head_bytes)
  group = max(g for g in range(1, min(fit, heads) + 1) if heads % g == 0)  # equal groups
  together = lambda: _attention(q, k, v, key_mask)
  if group >= heads:
    return together()

  def in_groups():  # split, not slices: its transpose is one concatenate, not a zero pad per group
    parts = (jnp.split(x, heads // group, axis=-3) for x in (q, k, v))
    return jnp.concatenate([_attention(*qkv, key_mask) for qkv in zip(*parts)], axis=-3)

  return jax.lax.platform_dependent(cpu=in_groups, default=together)


# Jitted, so the head groups (and autodiff's and remat's passes over them) trace it once per shape,
# not once a group; the forward compiles to the same program (a train step's backward may round an
# ulp otherwise). It cut a Pi3-large train step's trace over 3x (bench/RESULTS.md, start-up), on
# any platform: GPU hosts trace the CPU branch too.
@jax.jit
def _attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array | None) -> jax.Array:
  logits = jnp.matmul(q, jnp.swapaxes(k, -1, -2), preferred_element_type=jnp.float32)
  logits = logits * q.shape[-1] ** -0.5  # (..., heads, Tq, Tk)
  if key_mask is not None:
    logits = logits + key_bias(key_mask)[..., None, None, :]
  probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
  return precision.matmul(probs, v)  # (..., heads, Tq, d)


def key_bias(key_mask: jax.Array) -> jax.Array:
  """0 for True keys, MASKED_LOGIT for False ones: an additive logit bias, float32."""
  return jnp.where(key_mask, 0.0, MASKED_LOGIT).astype(jnp.float32)


class Attention(nn.Module):
  """Multi-head self-attention with a fused [q | k | v] projection.

  `qk_norm` adds per-head LayerNorms on q and k (eps 1e-5, PyTorch's default, as upstream);
  `rope_base` turns on RoPE2D, applied after the qk-norm and never to v.
  """
  num_heads: int
  qk_norm: bool = False
  rope_base: float | None = None
  dtype: Any = jnp.float32
  kernel_init: Any = torch_linear_init()

  @nn.compact
  def __call__(self, x: jax.Array, pos: jax.Array | None = None,
               key_mask: jax.Array | None = None) -> jax.Array:
    # x (..., T, C); key_mask bool, broadcastable to (..., T)
    *lead, T, C = x.shape
    hd = C // self.num_heads
    linear = lambda n, name: precision.Dense(n, dtype=self.dtype, kernel_init=self.kernel_init,
                                             name=name)
    qkv = linear(3 * C, "qkv")(x).reshape(*lead, T, 3, self.num_heads, hd)
    qkv = jnp.moveaxis(qkv, -4, -2)  # (..., 3, heads, T, hd): one transpose for all three
    # split, not slices: the backward is one concatenate, not three zero pads
    q, k, v = (part.squeeze(-4) for part in jnp.split(qkv, 3, axis=-4))
    if self.qk_norm:
      norm = lambda name: nn.LayerNorm(1e-5, dtype=self.dtype, use_fast_variance=False, name=name)
      q, k = norm("q_norm")(q), norm("k_norm")(k)
    if self.rope_base is not None:
      q = rope.apply_rope2d(q, pos, self.rope_base)
      k = rope.apply_rope2d(k, pos, self.rope_base)
    out = jnp.moveaxis(dot_product_attention(q, k, v, key_mask), -3, -2)  # (..., T, heads, hd)
    return linear(C, "proj")(out.reshape(*lead, T, C))


class CrossAttention(nn.Module):
  """Multi-head attention of queries x on a context: softmax(Q K^T / sqrt(d_head)) V.

  Separate q / k / v / out projections (`q`, `k`, `v`, `proj`); the output has the width of x.
  """
  num_heads: int
  dtype: Any = jnp.float32
  kernel_init: Any = nn.initializers.xavier_uniform()

  @nn.compact
  def __call__(self, x: jax.Array, context: jax.Array,
               key_mask: jax.Array | None = None) -> jax.Array:
    # x (..., Tq, C), context (..., Tk, C'); key_mask bool, broadcastable to (..., Tk)
    *lead, Tq, C = x.shape
    Tk = context.shape[-2]
    hd = C // self.num_heads
    if hd * self.num_heads != C:
      raise ValueError(f"width {C} is not a multiple of num_heads={self.num_heads}")
    linear = lambda name: precision.Dense(C, dtype=self.dtype, kernel_init=self.kernel_init,
                                          name=name)
    heads = lambda y, name: jnp.swapaxes(linear(name)(y).reshape(*y.shape[:-1], self.num_heads, hd),
                                         -2, -3)  # (..., heads, T, hd)
    out = dot_product_attention(heads(x, "q"), heads(context, "k"), heads(context, "v"), key_mask)
    return linear("proj")(jnp.swapaxes(out, -2, -3).reshape(*lead, Tq, C))
