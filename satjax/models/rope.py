"""2D rotary position embedding (RoPE2D) as Pi3 uses it, plus the token grid positions.

Pure functions, no parameters. Each head vector is split in two halves: the first half is
rotated by the token's row (y) position, the second by its column (x) position. Inside a half
of size D, channel j pairs with channel j + D/2 ("rotate-half", not interleaved), at frequency
base^(-2j/D). The tables are built in float32, as upstream does. A 16-bit x is rotated in float32
and rounded once, where upstream under autocast rounds after every op: on XLA:CPU each of those
roundings is a convert of its own, and they made RoPE a fifth of Pi3-large's bf16 forward
(bench/RESULTS.md, "bf16 at N = 2"). The backward is the rotation back, by -angle: one op like the
forward, where autodiff would transpose each split and concatenate (so RoPE has no forward-mode
derivative: `jax.jvp` through it raises).
"""

import functools

import jax
import jax.numpy as jnp


def grid_positions(h: int, w: int, num_registers: int) -> jnp.ndarray:
  """Integer (y, x) positions for `num_registers` tokens followed by an h x w patch grid.

  Patches sit at (row + 1, col + 1), the registers at (0, 0), so RoPE leaves registers unchanged.
  Returns an int32 array of shape (num_registers + h*w, 2).
  """
  rows, cols = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
  patches = jnp.stack([rows.ravel(), cols.ravel()], axis=-1) + 1  # (h*w, 2), row-major
  registers = jnp.zeros((num_registers, 2), patches.dtype)
  return jnp.concatenate([registers, patches], axis=0).astype(jnp.int32)


def _rope_1d(x: jnp.ndarray, pos: jnp.ndarray, base: float, inverse: bool) -> jnp.ndarray:
  """Rotate x (..., heads, T, D), float32 or wider, by integer positions pos (..., T); `inverse`
  rotates back."""
  d = x.shape[-1]
  inv_freq = 1.0 / (base ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d))  # (D/2,)
  angle = pos.astype(jnp.float32)[..., None] * inv_freq  # (..., T, D/2)
  angle = jnp.concatenate([angle, angle], axis=-1)[..., None, :, :]  # (..., 1, T, D)
  cos, sin = jnp.cos(angle), jnp.sin(angle)
  if inverse:
    sin = -sin
  x1, x2 = jnp.split(x, 2, axis=-1)
  rotated = jnp.concatenate([-x2, x1], axis=-1)
  return x * cos + rotated * sin


def apply_rope2d(x: jnp.ndarray, pos: jnp.ndarray, base: float = 100.0) -> jnp.ndarray:
  """RoPE2D on queries or keys.

  Args:
    x: (..., heads, T, head_dim), head_dim divisible by 4.
    pos: (..., T, 2) integer (y, x) positions.
    base: the frequency base (Pi3's 'rope100' means 100).
  """
  if x.shape[-1] % 4:
    raise ValueError(f"RoPE2D needs a head dim divisible by 4, got {x.shape[-1]}")
  return _rotate(x, pos, base)


def _rotation(x: jnp.ndarray, pos: jnp.ndarray, base: float, inverse: bool = False) -> jnp.ndarray:
  y, xx = jnp.split(x.astype(jnp.promote_types(x.dtype, jnp.float32)), 2, axis=-1)
  return jnp.concatenate([_rope_1d(y, pos[..., 0], base, inverse),
                          _rope_1d(xx, pos[..., 1], base, inverse)], axis=-1).astype(x.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _rotate(x, pos, base):
  return _rotation(x, pos, base)


# A rotation's transpose is its inverse; positions are integers, with no cotangent.
_rotate.defvjp(lambda x, pos, base: (_rotation(x, pos, base), pos),
               lambda base, pos, g: (_rotation(g, pos, base, inverse=True), None))
