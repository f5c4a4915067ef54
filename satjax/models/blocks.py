"""Transformer blocks shared by the DINOv2 encoder, the Pi3 decoder trunk and its head decoders."""

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax.models.attention import Attention, torch_linear_init

# Upstream uses PyTorch's exact (erf) GELU; Flax's default is the tanh approximation.
gelu = functools.partial(nn.gelu, approximate=False)


def layer_norm(name: str, dtype: Any) -> nn.LayerNorm:
  # Two-pass variance, as PyTorch computes it; eps 1e-6 as in every upstream block norm.
  return nn.LayerNorm(1e-6, dtype=dtype, use_fast_variance=False, name=name)


class Mlp(nn.Module):
  hidden_dim: int
  dtype: Any = jnp.float32
  kernel_init: Any = torch_linear_init()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    C = x.shape[-1]
    x = gelu(nn.Dense(self.hidden_dim, dtype=self.dtype, kernel_init=self.kernel_init, name="fc1")(x))
    return nn.Dense(C, dtype=self.dtype, kernel_init=self.kernel_init, name="fc2")(x)


class LayerScale(nn.Module):
  init_value: float

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
    return x * gamma.astype(x.dtype)


class Block(nn.Module):
  """Pre-norm block: x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x)).

  One class serves all three upstream variants:
    DINOv2 encoder   layer_scale=1.0,  no qk-norm, no RoPE;
    Pi3 decoder      layer_scale=0.01, qk-norm,    RoPE;
    head decoders    layer_scale=None, no qk-norm, RoPE.
  """
  num_heads: int
  mlp_dim: int
  layer_scale: float | None = None
  qk_norm: bool = False
  rope_base: float | None = None
  dtype: Any = jnp.float32
  kernel_init: Any = torch_linear_init()

  @nn.compact
  def __call__(self, x: jax.Array, pos: jax.Array | None = None) -> jax.Array:
    scale = (lambda name: LayerScale(self.layer_scale, name=name)) if self.layer_scale else (
        lambda name: (lambda y: y))
    attn = Attention(self.num_heads, self.qk_norm, self.rope_base, self.dtype, self.kernel_init,
                     name="attn")
    x = x + scale("ls1")(attn(layer_norm("norm1", self.dtype)(x), pos))
    mlp = Mlp(self.mlp_dim, self.dtype, self.kernel_init, name="mlp")
    return x + scale("ls2")(mlp(layer_norm("norm2", self.dtype)(x)))
