"""The three prediction heads of the satellite-augmented model: D_beta, D_C and D_dX.

Every head's last layer is zero-initialised, so a fresh model predicts beta = beta_prior, C = the
prior pose and dX = 0: training starts from the scale-free Pi3 reconstruction placed at the prior.
"""

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax import geometry
from satjax.models.blocks import gelu
from satjax.models.pi3 import unpatchify

zeros = nn.initializers.zeros


class ScaleHead(nn.Module):
  """D_beta: global average pool over the fused satellite tokens, one Dense, beta = exp(. + log prior)."""
  beta_prior: float

  @nn.compact
  def __call__(self, sat: jax.Array) -> jax.Array:
    pooled = sat.astype(jnp.float32).mean(axis=1)  # (B, d)
    log_beta = nn.Dense(1, kernel_init=zeros, name="proj")(pooled)[:, 0]  # (B,)
    return jnp.exp(log_beta + jnp.log(self.beta_prior))  # (B,), > 0, = prior at init


class OffsetHead(nn.Module):
  """D_C: MLP over the pooled fused satellite tokens -> C = (C_r, C_t) (camera 1 -> satellite frame).

    C_r = R_z(prior_yaw) . R_head . R_axes,   C_t = translation_scale * t_head + (0, 0, height_prior)
  R_axes (`geometry.CAMERA_TO_SATELLITE_AXES`) turns a level OpenCV camera to look north, R_z(prior_yaw)
  turns it to the prior heading (the noisy GPS yaw, counter-clockwise from north), and R_head is the
  learned correction: a rotation about z by one predicted angle (`rotation="yaw"`) or any rotation
  from a 6D vector through Gram-Schmidt (`rotation="6d"`). The last Dense is zero-initialised, so
  R_head = I and t_head = 0 at init: the first camera at height_prior above the patch centre (the
  GPS position, since patches are cut around it), looking along the prior heading.
  """
  hidden_dim: int
  rotation: str = "yaw"            # "yaw" | "6d"
  translation_scale: float = 10.0  # metres per unit of the raw output
  height_prior: float = 1.65       # metres above the ground plane z = 0

  @nn.compact
  def __call__(self, sat: jax.Array, prior_yaw: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    B = sat.shape[0]
    n_rot = {"yaw": 1, "6d": 6}.get(self.rotation)
    if n_rot is None:
      raise ValueError(f"rotation must be 'yaw' or '6d', got {self.rotation!r}")
    f = sat.astype(jnp.float32).mean(axis=1)  # (B, d)
    f = gelu(nn.Dense(self.hidden_dim, name="fc1")(f))
    f = gelu(nn.Dense(self.hidden_dim, name="fc2")(f))
    out = nn.Dense(n_rot + 3, kernel_init=zeros, name="out")(f)  # (B, n_rot + 3), 0 at init
    if self.rotation == "yaw":
      R_head = geometry.yaw_rotation(out[:, 0])
    else:
      R_head = geometry.rotation_from_6d(out[:, :6] + jnp.array(geometry.IDENTITY_6D))
    prior_yaw = jnp.zeros((B,)) if prior_yaw is None else prior_yaw
    axes = jnp.array(geometry.CAMERA_TO_SATELLITE_AXES)
    C_r = geometry.yaw_rotation(prior_yaw) @ R_head @ axes  # (B, 3, 3)
    C_t = self.translation_scale * out[:, n_rot:] + jnp.array([0.0, 0.0, self.height_prior])  # (B, 3)
    return C_r, C_t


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
