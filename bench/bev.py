"""BEV benchmark: splat and correlate time vs grid size, channels and search window; FFT vs conv.

  python bench/bev.py                          # the full table (a few minutes on 2 CPU cores)
  python bench/bev.py --sizes=64,128 --channels=16 --runs=5

Every row is jitted; the time is the median of --runs calls after one warm-up (compile excluded).
Levels follow KITTI's feature pyramid, m = 0.1958285 * 512 / S metres per cell (docs/datasets.md,
KITTI: frames and the satellite patch), BEV and satellite of the same size S. The splat scatters
--views x 64 x 128 points (a ground feature map per view). 'conv' is Boosting's formulation (a
grouped convolution, batch as groups) written here only for this comparison; satjax.bev.correlate
uses the FFT. 'fwd+bwd' is splat + FFT correlate + a scalar of d, differentiated w.r.t. the
points, features and satellite.
"""

import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from satjax import bev  # noqa: E402

_SIZES = flags.DEFINE_list("sizes", ["64", "128", "256"], "grid cells per side")
_CHANNELS = flags.DEFINE_list("channels", ["16", "64"], "feature channels")
_RADII = flags.DEFINE_list("radii", ["20", "30"], "search radius in metres")
_VIEWS = flags.DEFINE_integer("views", 3, "ground views of 64 x 128 points each", lower_bound=1)
_BATCH = flags.DEFINE_integer("batch", 1, "batch size", lower_bound=1)
_RUNS = flags.DEFINE_integer("runs", 5, "timed calls per row (after one warm-up)",
                             lower_bound=1)
_CONV = flags.DEFINE_bool("conv", True, "also time the grouped-convolution correlation")


def correlate_conv(bev_, sat, mask, search, eps=1e-6):
  """Same d as satjax.bev.correlate, through lax.conv_general_dilated (batch as feature groups)."""
  B, _, _, C = bev_.shape
  o, k = search.crop, search.template
  mk = mask[:, o:o + k, o:o + k]  # (B, k, k)
  t = bev_[:, o:o + k, o:o + k] * mk[..., None]  # (B, k, k, C)
  t_norm = jnp.sqrt(jnp.maximum(jnp.sum(t * t, axis=(1, 2, 3)), eps * eps))[:, None, None]

  def grouped(image, kernel):  # (B, S, S, c) x (B, k, k, c) -> (B, map, map)
    c = image.shape[-1]
    lhs = jnp.moveaxis(image, 0, -2).reshape(1, *image.shape[1:3], B * c)  # (1, S, S, B*c)
    rhs = jnp.moveaxis(kernel, 0, -1)  # (k, k, c, B): HWIO, one output per group
    out = jax.lax.conv_general_dilated(lhs, rhs, (1, 1), "VALID", feature_group_count=B,
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jnp.moveaxis(out[0], -1, 0)  # (B, map, map)

  num = grouped(sat, t * mk[..., None])
  win2 = grouped(jnp.sum(sat * sat, -1, keepdims=True), (mk * mk)[..., None])
  return 2.0 - 2.0 * num / (t_norm * jnp.sqrt(jnp.maximum(win2, eps * eps)))


def _median_ms(fn, *args, runs: int) -> float:
  jax.block_until_ready(fn(*args))  # compile + warm-up
  times = []
  for _ in range(runs):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return 1e3 * statistics.median(times)


def main(argv):
  del argv
  B, runs, P = _BATCH.value, _RUNS.value, _VIEWS.value * 64 * 128
  print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, B={B}, P={P} points, "
        f"median of {runs}, times in ms")
  print(f"{'S':>4} {'m/cell':>7} {'C':>3} {'±m':>3} {'R':>3} {'tmpl':>4} {'map':>4} | {'splat':>8} "
        f"{'corr fft':>9} {'corr conv':>9} | {'fwd+bwd':>8}  max|fft-conv|")
  rng = np.random.default_rng(0)
  for S in map(int, _SIZES.value):
    m = 0.1958285 * 512 / S
    grid = bev.BevGrid(S, m)
    half = S * m / 2
    pts = np.concatenate([rng.uniform(-half, half, (B, P, 2)), rng.uniform(-0.5, 3, (B, P, 1))], -1)
    pts = jnp.asarray(pts, jnp.float32)
    for C in map(int, _CHANNELS.value):
      feats = jnp.asarray(rng.normal(size=(B, P, C)), jnp.float32)
      sat = jnp.asarray(rng.normal(size=(B, S, S, C)), jnp.float32)
      splat = jax.jit(lambda f, p: bev.splat(f, p, None, grid))
      t_splat = _median_ms(splat, feats, pts, runs=runs)
      out, occ = splat(feats, pts)
      mask = jnp.minimum(occ, 1.0)
      for radius in map(float, _RADII.value):
        search = bev.make_search(grid, S, radius)
        fft = jax.jit(lambda b_, s_, k_: bev.correlate(b_, s_, k_, search))
        t_fft = _median_ms(fft, out, sat, mask, runs=runs)
        conv_col, diff = f"{'-':>9}", ""
        if _CONV.value:
          conv = jax.jit(lambda b_, s_, k_: correlate_conv(b_, s_, k_, search))
          try:
            conv_col = f"{_median_ms(conv, out, sat, mask, runs=runs):9.2f}"
            diff = f"{float(jnp.max(jnp.abs(fft(out, sat, mask) - conv(out, sat, mask)))):.1e}"
          except jax.errors.JaxRuntimeError as e:  # XLA:CPU's conv runs out of scratch at S=256, C=64
            conv_col, diff = f"{'failed':>9}", str(e).splitlines()[0][:40]

        def loss(f, p, s_):
          b_, o_ = bev.splat(f, p, None, grid)
          return jnp.sum(bev.correlate(b_, s_, jnp.minimum(o_, 1.0), search))

        step = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
        t_step = _median_ms(step, feats, pts, sat, runs=runs)
        print(f"{S:4d} {m:7.3f} {C:3d} {radius:3.0f} {search.radius_cells:3d} {search.template:4d} "
              f"{search.map_size:4d} | {t_splat:8.2f} {t_fft:9.2f} {conv_col} | {t_step:8.2f}  {diff}",
              flush=True)


if __name__ == "__main__":
  app.run(main)
