"""The Pi3 rows of the benchmarks as models, and the sizes upstream builds them at: what
bench/pi3_forward.py, pi3_profile.py, pi3_vs_torch.py and pi3_load.py share (no flags here)."""

from bench.timing import PI3_ROWS as ROWS

UPSTREAM_OUTPUTS = ("points", "local_points", "conf", "camera_poses")  # what upstream returns


def upstream_forward(model):
  """jit(params, images) -> the four outputs upstream's forward returns. Returning "points" alone
  let XLA drop the conf decoder and head (6.9 % of the FLOPs at 224x224), which upstream computes."""
  import jax
  return jax.jit(lambda params, images: {k: v for k, v in model.apply({"params": params}, images)
                                         .items() if k in UPSTREAM_OUTPUTS})


def images(row: str):
  """The row's random images, (B, N, H, W, 3) in [0, 1]."""
  import jax
  _, B, N, H, W = ROWS[row]
  return jax.random.uniform(jax.random.key(101), (B, N, H, W, 3))


def model_and_shapes(row: str, dtype: str):
  """The row's model and its params as ShapeDtypeStructs (nothing allocated)."""
  from satjax.models.convert import param_shapes
  from satjax.models.pi3 import Pi3, Pi3Config

  cfg = getattr(Pi3Config, ROWS[row][0])(compute_dtype=dtype)
  return Pi3(cfg), param_shapes(cfg)


def build(row: str, dtype: str):
  """The row's model, its random weights and images: (Pi3 module, params, (B, N, H, W, 3))."""
  import jax
  import numpy as np
  from satjax.models.convert import empty_pages

  model, shapes = model_and_shapes(row, dtype)
  rng = np.random.default_rng(0)

  def draw(shape):  # uniform with std 0.02 (5x faster than numpy's normal), drawn into the buffer
    leaf = empty_pages(shape.shape, np.float32)  # that the jax array then is, as loading does
    rng.random(out=leaf.reshape(-1), dtype=np.float32)
    leaf -= 0.5
    leaf *= 0.02 * 12 ** 0.5
    return jax.device_put(leaf)

  # Leaf by leaf on the host: `jit(model.init)` of the large model peaks at 2.4x the weights, and a
  # jitted normal per leaf compiles a program per distinct shape (18-22 s of the large build).
  return model, jax.tree.map(draw, shapes), images(row)


def upstream_dims(preset: str) -> dict | None:
  """What bench/_torch_pi3_row.py needs to build upstream Pi3 at the preset's sizes; None for
  "large", which is upstream's `Pi3()` as it is."""
  if preset == "large":
    return None
  from satjax.models.pi3 import HEAD_DECODERS, Pi3Config
  cfg = getattr(Pi3Config, preset)()
  enc = cfg.encoder

  def ratio(mlp_dim: int, width: int) -> int:
    if mlp_dim % width:
      raise ValueError(f"upstream takes an integer mlp_ratio; {mlp_dim} / {width} is not one")
    return mlp_dim // width

  fixed = dict(patch_size=(enc.patch_size, 14), dec_registers=(cfg.dec_registers, 5),
               rope_base=(cfg.rope_base, 100.0))  # upstream's constructor fixes these
  if any(ours != theirs for ours, theirs in fixed.values()):
    raise ValueError(f"upstream Pi3 fixes (ours, upstream's) {fixed}")
  heads = {k: dict(width=h.width, depth=h.depth, num_heads=h.num_heads,
                   mlp_ratio=ratio(h.mlp_dim, h.width), out_dim=h.out_dim)
           for k in HEAD_DECODERS for h in [getattr(cfg, k)]}
  return dict(encoder=dict(width=enc.width, depth=enc.depth, num_heads=enc.num_heads,
                           mlp_ratio=ratio(enc.mlp_dim, enc.width), pos_grid=enc.pos_grid,
                           num_registers=enc.num_registers, patch_size=enc.patch_size),
              dec_width=cfg.dec_width, dec_depth=cfg.dec_depth, dec_heads=cfg.dec_heads,
              dec_mlp_ratio=ratio(cfg.dec_mlp_dim, cfg.dec_width), heads=heads)
