"""The Pi3 rows of the benchmarks as models: bench/pi3_forward.py and bench/pi3_profile.py build
them here (no flags, so both import it)."""

from bench.timing import PI3_ROWS as ROWS

UPSTREAM_OUTPUTS = ("points", "local_points", "conf", "camera_poses")  # what upstream returns


def build(row: str, dtype: str):
  """The row's model, its random weights and images: (Pi3 module, params, (B, N, H, W, 3))."""
  import jax
  from satjax.models.convert import param_shapes
  from satjax.models.pi3 import Pi3, Pi3Config

  preset, B, N, H, W = ROWS[row]
  cfg = getattr(Pi3Config, preset)(compute_dtype=dtype)
  images = jax.random.uniform(jax.random.key(101), (B, N, H, W, 3))
  # Random weights leaf by leaf (`jit(model.init)` of the large model peaks at 2.4x the weights),
  # each drawn and scaled in one program: no temporary leaf-sized buffer is left to the allocator.
  shapes = param_shapes(cfg)
  keys = jax.tree.unflatten(jax.tree.structure(shapes),
                            jax.random.split(jax.random.key(0), len(jax.tree.leaves(shapes))))
  draw = jax.jit(lambda key, shape: 0.02 * jax.random.normal(key, shape), static_argnums=1)
  params = jax.tree.map(lambda s, k: draw(k, s.shape), shapes, keys)
  return Pi3(cfg), jax.block_until_ready(params), images
