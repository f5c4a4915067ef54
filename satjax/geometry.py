"""Small pure rotation and pose helpers (jnp only, no modules).

Poses are (..., 4, 4) homogeneous camera-to-frame matrices [R | t; 0 0 0 1]; points are (..., 3).
Camera frames are OpenCV (x right, y down, z forward); the satellite frame is the one of
docs/conventions.md: metres, origin on the ground under the patch centre, x along the patch's
columns, y against its rows, z up. Yaw is counter-clockwise from the satellite frame's +x axis.
"""

import jax
import jax.numpy as jnp

# The level OpenCV camera with yaw 0 (looking along +x) in the satellite frame: x_cam (right) -> -y,
# y_cam (down) -> -z, z_cam (forward) -> +x. Columns are those images; R_z(yaw) @ this is the level
# camera with that yaw (`satjax.data.geo.level_camera_to_world`).
CAMERA_TO_SATELLITE_AXES = ((0.0, 0.0, 1.0),
                            (-1.0, 0.0, 0.0),
                            (0.0, -1.0, 0.0))


def yaw_rotation(yaw: jax.Array) -> jax.Array:
  """(...,) angles in radians -> (..., 3, 3) rotations about +z (counter-clockwise seen from above)."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
  rows = [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)]
  return jnp.stack(rows, axis=-2)  # (..., 3, 3)


def heading(R: jax.Array) -> jax.Array:
  """(..., 3, 3) camera -> satellite rotations -> (...,) yaw of the optical axis (CCW from +x)."""
  return jnp.arctan2(R[..., 1, 2], R[..., 0, 2])


def rotation_from_6d(x: jax.Array) -> jax.Array:
  """(..., 6) -> (..., 3, 3): Gram-Schmidt on two 3-vectors a1 = x[:3], a2 = x[3:] (Zhou et al. 2019).

  The columns of the result are b1 = a1/|a1|, b2 = the unit part of a2 orthogonal to b1, b3 = b1 x b2,
  so x = (1, 0, 0, 0, 1, 0) gives the identity and the result is a proper rotation wherever a1 and
  the part of a2 orthogonal to it are longer than 1e-8. The norms are floored there, under the
  square root: a zero vector (a2 parallel to a1) has a finite gradient, where sqrt's at 0 is
  infinite and made the whole gradient NaN; the price is that such a degenerate input gives a
  singular matrix (x = (1, 0, 0, 2, 0, 0): columns (1, 0, 0), 0, 0), not a rotation.
  """
  norm = lambda a: jnp.sqrt(jnp.maximum(jnp.sum(a * a, axis=-1, keepdims=True), 1e-16))
  a1, a2 = x[..., :3], x[..., 3:]
  b1 = a1 / norm(a1)
  a2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
  b2 = a2 / norm(a2)
  b3 = jnp.cross(b1, b2)
  return jnp.stack([b1, b2, b3], axis=-1)  # (..., 3, 3), columns b1 b2 b3


IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def make_pose(R: jax.Array, t: jax.Array) -> jax.Array:
  """(..., 3, 3) and (..., 3) -> (..., 4, 4)."""
  top = jnp.concatenate([R, t[..., :, None]], axis=-1)  # (..., 3, 4)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), (*top.shape[:-2], 1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def invert_pose(T: jax.Array) -> jax.Array:
  """Inverse of a rigid (..., 4, 4) pose: [R^T | -R^T t]."""
  Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
  return make_pose(Rt, -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def relative_to_first(poses: jax.Array) -> jax.Array:
  """(B, N, 4, 4) camera-to-shared poses -> T_1^-1 T_i: camera-to-first-camera, view 0 the identity."""
  return jnp.einsum("bij,bnjk->bnik", invert_pose(poses[:, 0]), poses)


def transform_points(T: jax.Array, X: jax.Array) -> jax.Array:
  """(B, N, 4, 4) poses applied to (B, N, H, W, 3) points -> (B, N, H, W, 3)."""
  return jnp.einsum("bnij,bnhwj->bnhwi", T[..., :3, :3], X) + T[:, :, None, None, :3, 3]


def is_rotation(R, atol: float = 1e-5) -> bool:
  """Host-side check: orthonormal with determinant +1 (for tests and asserts)."""
  import numpy as np
  R = np.asarray(R, np.float64)
  eye = np.broadcast_to(np.eye(3), R.shape)
  return bool(np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=atol)
              and np.allclose(np.linalg.det(R), 1.0, atol=atol))
