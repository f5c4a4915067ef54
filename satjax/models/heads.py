"""The three prediction heads of the satellite-augmented model: D_beta, D_C and D_dX.

Every head's last layer is zero-initialised, so a fresh model predicts beta = beta_prior, C = the
prior pose and dX = 0: training starts from the scale-free Pi3 reconstruction placed at the prior.
Heads that pool tokens take a mask, so the tokens of padded views weigh nothing.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax import geometry
from satjax.models.blocks import gelu
from satjax.models.pi3 import unpatchify

zeros = nn.initializers.zeros


def masked_mean(tokens: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """(B, T, d) tokens -> (B, d) float32 mean over the tokens where mask (B, T) is True (None: all).
  """
  tokens = tokens.astype(jnp.float32)
  if mask is None:
    return tokens.mean(axis=1)
  w = mask.astype(jnp.float32)[..., None]  # (B, T, 1)
  return (tokens * w).sum(axis=1) / jnp.maximum(w.sum(axis=1), 1.0)


class ScaleHead(nn.Module):
  """D_beta: global average pool over the fused tokens, one Dense, beta = exp(. + log prior)."""
  beta_prior: float

  @nn.compact
  def __call__(self, tokens: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    # tokens (B, T, d): the fused satellite tokens, or the ground stream (mask: its real views)
    log_beta = nn.Dense(1, kernel_init=zeros, name="proj")(masked_mean(tokens, mask))[:, 0]  # (B,)
    return jnp.exp(log_beta + jnp.log(self.beta_prior))  # (B,), > 0, = prior at init


class OffsetHead(nn.Module):
  """D_C: MLP over the pooled fused tokens -> C = (C_r, C_t), camera 0 -> satellite frame.

    C_r = R_z(yaw) . R_head . R_axes
    C_t = (x, y, height_prior) + R_z(yaw) . translation_scale * t_head
  for the prior (x, y, yaw) of the query camera (metres in the satellite frame, yaw
  counter-clockwise from its +x axis). R_axes (`geometry.CAMERA_TO_SATELLITE_AXES`) is the level
  camera looking along +x, R_z(yaw) turns it to the prior heading, and R_head is the learned
  correction in the prior-heading frame: a rotation about z by one predicted angle
  (`rotation="yaw"`), any rotation from a 6D vector through Gram-Schmidt (`rotation="6d"`), or
  none (`rotation="prior"`: the prior's heading is the truth, as in Oxford's protocol, orientation
  known); t_head is the learned offset in that frame (forward, left, up). The last Dense is
  zero-initialised, so at init C is exactly the level camera at (x, y, height_prior) looking along
  yaw (`satjax.data.geo.level_camera_to_world`).
  """
  hidden_dim: int
  rotation: str = "yaw"            # "yaw" | "6d" | "prior"
  translation_scale: float = 10.0  # metres per unit of the raw output
  height_prior: float = 1.65       # metres above the ground plane z = 0

  @nn.compact
  def __call__(self, tokens: jax.Array, prior: jax.Array,
               mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    # tokens (B, T, d), prior (B, 3) = (x, y, yaw), mask (B, T) bool or None
    n_rot = {"yaw": 1, "6d": 6, "prior": 0}.get(self.rotation)
    if n_rot is None:
      raise ValueError(f"rotation must be 'yaw', '6d' or 'prior', got {self.rotation!r}")
    f = masked_mean(tokens, mask)  # (B, d)
    f = gelu(nn.Dense(self.hidden_dim, name="fc1")(f))
    f = gelu(nn.Dense(self.hidden_dim, name="fc2")(f))
    out = nn.Dense(n_rot + 3, kernel_init=zeros, name="out")(f)  # (B, n_rot + 3), 0 at init
    if self.rotation == "prior":
      R_head = jnp.broadcast_to(jnp.eye(3), (out.shape[0], 3, 3))
    elif self.rotation == "yaw":
      R_head = geometry.yaw_rotation(out[:, 0])
    else:
      R_head = geometry.rotation_from_6d(out[:, :6] + jnp.array(geometry.IDENTITY_6D))
    prior = prior.astype(jnp.float32)
    R_prior = geometry.yaw_rotation(prior[:, 2])  # (B, 3, 3)
    C_r = R_prior @ R_head @ jnp.array(geometry.CAMERA_TO_SATELLITE_AXES)  # (B, 3, 3)
    origin = jnp.concatenate([prior[:, :2], jnp.full_like(prior[:, :1], self.height_prior)], -1)
    offset = self.translation_scale * out[:, n_rot:]  # (B, 3), metres, prior-heading frame
    return C_r, origin + jnp.einsum("bij,bj->bi", R_prior, offset)


class CorrectionHead(nn.Module):
  """D_dX: one Dense per fused ground token to 3 x p x p pixels (the LinearPts3d pattern), zero-init.

  Output in Pi3's scale-free camera-frame units, added to X before the scale: X' = beta (X + dX).
  """
  patch_size: int = 14

  @nn.compact
  def __call__(self, ground: jax.Array, N: int, h: int, w: int) -> jax.Array:
    p = self.patch_size
    x = nn.Dense(3 * p * p, kernel_init=zeros, name="proj")(ground.astype(jnp.float32))  # (B, NP, 3pp)
    return unpatchify(x, N, h, w, 3, p)  # (B, N, H, W, 3)
