"""DINOv2 ViT with register tokens, the encoder of Pi3 (upstream `dinov2_vitl14_reg`)."""

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax.models.blocks import layer_norm, stacked_block

# timm's ViT init, encoder only; one object, as the jitted blocks' trace cache keys on it
ENCODER_INIT = nn.initializers.truncated_normal(0.02)


@dataclasses.dataclass(frozen=True)
class ViTConfig:
  width: int = 1024
  depth: int = 24
  num_heads: int = 16
  mlp_dim: int = 4096
  num_registers: int = 4
  pos_grid: int = 37  # side of the stored position-embedding grid (518 px / 14)
  patch_size: int = 14


def interpolate_pos_embed(pos_embed: jax.Array, h: int, w: int, square_image: bool) -> jax.Array:
  """Resize the stored (1, 1 + M*M, C) embedding to an h x w patch grid: (1, 1 + h*w, C).

  Upstream uses torch's antialiased bicubic (Keys a=-0.5, border-renormalised taps, also when
  upsampling), which `jax.image.resize(..., "cubic", antialias=True)` reproduces. The stored
  grid is used as it is only when the grid matches and the image is square, as upstream.
  """
  _, n, C = pos_embed.shape
  M = math.isqrt(n - 1)
  if h * w == M * M and square_image:
    return pos_embed
  grid = pos_embed[0, 1:].astype(jnp.float32).reshape(M, M, C)
  grid = jax.image.resize(grid, (h, w, C), method="cubic", antialias=True)  # (h, w, C)
  return jnp.concatenate([pos_embed[:, :1], grid.reshape(1, h * w, C)], axis=1)


class PatchEmbed(nn.Module):
  width: int
  patch_size: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    p = self.patch_size
    x = nn.Conv(self.width, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype,
                name="proj")(x)  # (B, h, w, C)
    return x.reshape(x.shape[0], -1, self.width)  # (B, h*w, C), row-major


class DinoV2(nn.Module):
  """Takes ImageNet-normalised NHWC images (B, H, W, 3); returns DINOv2's feature dict."""
  config: ViTConfig
  dtype: Any = jnp.float32
  remat: bool = False

  @nn.compact
  def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
    cfg = self.config
    B, H, W, _ = x.shape
    h, w = H // cfg.patch_size, W // cfg.patch_size
    C, R = cfg.width, cfg.num_registers
    tiny_normal = nn.initializers.normal(1e-6)
    cls_token = self.param("cls_token", tiny_normal, (1, 1, C))
    pos_embed = self.param("pos_embed", nn.initializers.truncated_normal(0.02),
                           (1, 1 + cfg.pos_grid ** 2, C))
    registers = self.param("register_tokens", tiny_normal, (1, R, C))

    patches = PatchEmbed(C, cfg.patch_size, self.dtype, name="patch_embed")(x)  # (B, P, C)
    self.sow("intermediates", "enc_patch_embed", patches)
    pos = interpolate_pos_embed(pos_embed, h, w, square_image=H == W)  # (1, 1+P, C)
    self.sow("intermediates", "enc_pos_embed", pos)
    # The residual stream is float32 whatever the compute dtype, as torch autocast keeps it
    # upstream: a bf16 one rounds away a layer's update (3x the error at Pi3-large's depth).
    x = jnp.concatenate([jnp.broadcast_to(cls_token, (B, 1, C)), patches.astype(jnp.float32)], 1)
    x = x + pos  # (B, 1+P, C)
    # Registers go in after the position embedding, between cls and patches, with no embedding.
    x = jnp.concatenate([x[:, :1], jnp.broadcast_to(registers, (B, R, C)).astype(x.dtype), x[:, 1:]],
                        axis=1)  # (B, 1+R+P, C)
    self.sow("intermediates", "enc_tokens_in", x)

    block = stacked_block(self.remat)
    for i in range(cfg.depth):
      x = block(cfg.num_heads, cfg.mlp_dim, layer_scale=1.0, dtype=self.dtype,
                kernel_init=ENCODER_INIT, name=f"blocks_{i}")(x)
      self.sow("intermediates", f"enc_block_{i}", x)
    x_norm = layer_norm("norm", jnp.float32)(x)  # float32 out, as a LayerNorm under autocast
    return {
        "x_norm_clstoken": x_norm[:, 0],          # (B, C)
        "x_norm_regtokens": x_norm[:, 1:1 + R],   # (B, R, C)
        "x_norm_patchtokens": x_norm[:, 1 + R:],  # (B, P, C)
        "x_prenorm": x,                           # (B, 1+R+P, C)
    }
