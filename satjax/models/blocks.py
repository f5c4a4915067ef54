"""Transformer blocks: the one shared by the DINOv2 encoder, the Pi3 trunk and its head decoders, and
the bidirectional satellite <-> ground fusion block."""

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax.models import precision
from satjax.models.attention import Attention, CrossAttention, torch_linear_init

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
    linear = lambda n, name: precision.Dense(n, dtype=self.dtype, kernel_init=self.kernel_init,
                                             name=name)
    x = gelu(linear(self.hidden_dim, "fc1")(x))
    return linear(C, "fc2")(x)


class LayerScale(nn.Module):
  init_value: float

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
    return x * gamma  # a 16-bit x is promoted to float32, as under torch autocast


class Block(nn.Module):
  """Pre-norm block: x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x)).

  One class serves all three upstream variants:
    DINOv2 encoder   layer_scale=1.0,  no qk-norm, no RoPE;
    Pi3 decoder      layer_scale=0.01, qk-norm,    RoPE;
    head decoders    layer_scale=None, no qk-norm, RoPE.
  With a 16-bit `dtype` the norms' outputs and the attention and MLP run in it; the residual x
  keeps its own dtype where a float32 LayerScale promotes the update (the encoder and the trunk,
  float32 as under torch autocast upstream; the head decoders' stay 16-bit, as upstream's do).
  """
  num_heads: int
  mlp_dim: int
  layer_scale: float | None = None
  qk_norm: bool = False
  rope_base: float | None = None
  dtype: Any = jnp.float32
  kernel_init: Any = torch_linear_init()

  @nn.compact
  def __call__(self, x: jax.Array, pos: jax.Array | None = None,
               key_mask: jax.Array | None = None) -> jax.Array:
    # x (..., T, C); pos (..., T, 2) with RoPE; key_mask bool, broadcastable to (..., T)
    scale = (lambda name: LayerScale(self.layer_scale, name=name)) if self.layer_scale else (
        lambda name: (lambda y: y))
    attn = Attention(self.num_heads, self.qk_norm, self.rope_base, self.dtype, self.kernel_init,
                     name="attn")
    x = x + scale("ls1")(attn(layer_norm("norm1", self.dtype)(x), pos, key_mask))
    mlp = Mlp(self.mlp_dim, self.dtype, self.kernel_init, name="mlp")
    return x + scale("ls2")(mlp(layer_norm("norm2", self.dtype)(x)))


# Flax's lifted jit, keyed on a block's fields (not its name): the tens of identical blocks of a
# stack trace once per config and shape, and so do autodiff's and remat's passes over them. XLA
# inlines the calls; the Pi3-large forward compiles to the same bits. A Pi3-large train step's
# setup, trace and lowering: 50 -> 17 s (bench/startup.py). Its random init draws other values.
_JittedBlock = nn.jit(Block)


def stacked_block(remat: bool = False) -> type[nn.Module]:
  """Block as the layer of a deep stack (the encoder, the trunk, the head decoders); `remat`
  rematerialises each one in the backward pass."""
  return nn.remat(_JittedBlock) if remat else _JittedBlock


class BidirectionalBlock(nn.Module):
  """One layer of satellite <-> ground cross-attention, pre-norm, residual, then an MLP per stream.

    F_S <- F_S + CA_S(LN(F_S), LN(F_G))      satellite queries the ground tokens
    F_G <- F_G + CA_G(LN(F_G), LN(F_S))      ground queries the satellite tokens
  both computed from the features before this layer (each direction has its own projections, as
  W^S_{Q,K,V} and W^G_{Q,K,V} in the paper), then F <- F + MLP(LN(F)) for each stream.
  `ground_mask` (B, N*P) bool hides the tokens of padded views from the satellite queries.
  `ground_update` names the modules only the ground stream's update reads (its attention, MLP and
  the MLP's norm; ground_norm1 feeds the satellite queries too): the last layer's are read by D_dX
  alone, and are named for it so the optimiser trains them with it (satmetric.Fusion).
  """
  num_heads: int
  mlp_dim: int
  dtype: Any = jnp.float32
  ground_update: str = "ground"

  @nn.compact
  def __call__(self, sat: jax.Array, ground: jax.Array,
               ground_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    # sat (B, M, d), ground (B, N*P, d)
    sat_n = layer_norm("sat_norm1", self.dtype)(sat)
    ground_n = layer_norm("ground_norm1", self.dtype)(ground)
    sat = sat + CrossAttention(self.num_heads, self.dtype, name="sat_attn")(sat_n, ground_n,
                                                                            ground_mask)
    g = self.ground_update
    ground = ground + CrossAttention(self.num_heads, self.dtype, name=f"{g}_attn")(ground_n, sat_n)
    sat = sat + Mlp(self.mlp_dim, self.dtype, name="sat_mlp")(layer_norm("sat_norm2", self.dtype)(sat))
    ground = ground + Mlp(self.mlp_dim, self.dtype, name=f"{g}_mlp")(
        layer_norm(f"{g}_norm2", self.dtype)(ground))
    return sat, ground
