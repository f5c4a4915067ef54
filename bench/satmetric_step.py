"""Satellite-augmented model benchmark: forward and forward+backward time, peak RSS, per row.

  python bench/satmetric_step.py                        # the default rows, a fresh process per cell
  python bench/satmetric_step.py --rows=tiny_n1,large_224_s224_n1 --modes=fwd,fwd_bwd --runs=3
  python bench/satmetric_step.py --rows=large_224_s224_n1 --dtypes=float32,bfloat16

fwd is `satmetric.forward` reduced to a scalar loss; fwd_bwd is `jax.value_and_grad` of that loss
w.r.t. the trainable subtree (satellite clone, fusion, heads, align; the ground Pi3 frozen), the
work of one training step without the optimizer update. The loss touches points_sat, f_ground and
f_sat, so every trainable module is in the backward. Times are the median of --runs calls after one
warm-up; peak RSS is the whole process (weights of both Pi3 copies included: 2 x 3.6 GiB for large).
Large rows use random weights: speed does not depend on their values. --dtypes sets Pi3's
compute dtype (params stay float32; the fusion follows the trunk's dtype, as in training).
"""

import json
import os
import resource
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402

ROWS = {  # name: (preset, B, N, H, W, satellite px, remat)
    "tiny_n1": ("tiny", 1, 1, 56, 84, 42, False),
    "tiny_n2": ("tiny", 1, 2, 56, 84, 42, False),
    "tiny_n3": ("tiny", 1, 3, 56, 84, 42, False),
    "tiny_n3_s518": ("tiny", 1, 3, 56, 84, 518, False),
    "large_224_s224_n1": ("large", 1, 1, 224, 224, 224, False),
    "large_224_s224_n2": ("large", 1, 2, 224, 224, 224, False),
    "large_224_s224_n3": ("large", 1, 3, 224, 224, 224, False),
    "large_224_s518_n1": ("large", 1, 1, 224, 224, 518, False),
    "large_224_s518_n1_remat": ("large", 1, 1, 224, 224, 518, True),
}
DEFAULT_ROWS = ["tiny_n1", "tiny_n2", "tiny_n3", "tiny_n3_s518", "large_224_s224_n1",
                "large_224_s224_n2", "large_224_s518_n1"]
MODES, DTYPES = ("fwd", "fwd_bwd"), ("float32", "bfloat16")
_ROWS = flags.DEFINE_list("rows", DEFAULT_ROWS, "rows to run")
_MODES = flags.DEFINE_list("modes", list(MODES), "fwd and/or fwd_bwd")
_DTYPES = flags.DEFINE_list("dtypes", ["float32"], "Pi3 compute dtypes (float32, bfloat16)")
_RUNS = flags.DEFINE_integer("runs", 3, "timed calls per cell (after one warm-up)",
                            lower_bound=1)
_ONE = flags.DEFINE_string("one", None, "internal: run one 'row:mode:dtype' in this process")


def run_one(row: str, mode: str, dtype: str, runs: int) -> dict:
  import dataclasses

  import jax
  import jax.numpy as jnp
  from satjax.models import satmetric
  from satjax.models.pi3 import Pi3
  from satjax.models.satmetric import SatMetricConfig

  preset, B, N, H, W, S, remat = ROWS[row]
  config = getattr(SatMetricConfig, preset)(satellite_input_size=S)
  config = dataclasses.replace(config, pi3=dataclasses.replace(config.pi3, remat=remat,
                                                               compute_dtype=dtype))
  p = config.pi3.encoder.patch_size
  t = time.perf_counter()
  pi3_params = jax.jit(Pi3(config.pi3).init)(jax.random.key(0), jnp.zeros((1, 1, p, p, 3)))["params"]
  params = satmetric.init_params(jax.random.key(1), config, pi3_params)
  del pi3_params
  init_s = time.perf_counter() - t
  images = jax.random.uniform(jax.random.key(2), (B, N, H, W, 3))
  satellite = jax.random.uniform(jax.random.key(3), (B, S, S, 3))
  prior, view_mask = jnp.zeros((B, 3)), jnp.ones((B, N), bool)
  frozen = {"ground": params.pop("ground")}  # the paper's training differentiates the rest
  trainable = params

  def loss(trainable, frozen, images, satellite, prior, view_mask):
    out = satmetric.forward(config, {**frozen, **trainable}, images, satellite, prior, view_mask)
    return out["points_sat"].mean() + out["f_ground"].mean() + out["f_sat"].mean()

  fn = jax.jit(loss if mode == "fwd" else jax.value_and_grad(loss))
  args = (trainable, frozen, images, satellite, prior, view_mask)
  t = time.perf_counter()
  compiled = fn.lower(*args).compile()
  compile_s = time.perf_counter() - t
  seconds = timing.median_seconds(lambda: jax.block_until_ready(compiled(*args)), runs)
  n_params = lambda tree: sum(x.size for x in jax.tree.leaves(tree))
  return dict(row=row, mode=mode, dtype=dtype, preset=preset, N=N, HxW=f"{H}x{W}", S=S, remat=remat,
              init_s=init_s, compile_s=compile_s, seconds=seconds,
              trainable_m=n_params(trainable) / 1e6, frozen_m=n_params(frozen) / 1e6,
              peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
              device=str(jax.devices()[0].device_kind))


def main(argv):
  del argv
  if _ONE.value:
    row, mode, dtype = _ONE.value.split(":")
    print(json.dumps(run_one(row, mode, dtype, _RUNS.value)))
    return
  # Refused here, not per cell: run_one times any mode but "fwd" as fwd_bwd, under its name.
  unknown = ([r for r in _ROWS.value if r not in ROWS] + [m for m in _MODES.value if m not in MODES]
             + [d for d in _DTYPES.value if d not in DTYPES])
  if unknown:
    raise app.UsageError(f"unknown rows, modes or dtypes {unknown}; the rows are {list(ROWS)}, "
                         f"the modes {list(MODES)}, the dtypes {list(DTYPES)}")
  print("| preset | N | ground HxW | satellite px | remat | dtype | mode | trainable M | frozen M "
        "| init s | compile s | median s | peak RSS GiB |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
  device, failures = "?", []
  for row in _ROWS.value:
    for mode in _MODES.value:
      for dtype in _DTYPES.value:
        r = timing.run_isolated(__file__, [f"--one={row}:{mode}:{dtype}", f"--runs={_RUNS.value}"])
        if isinstance(r, str):
          print(f"| {row} | {dtype} | {mode} | failed: {r} |", flush=True)
          failures.append(f"{row} {dtype} {mode}: {r}")
          continue
        device = r["device"]
        print(f"| {r['preset']} | {r['N']} | {r['HxW']} | {r['S']} | {r['remat']} | {dtype} | "
              f"{mode} | {r['trainable_m']:.1f} | {r['frozen_m']:.1f} | {r['init_s']:.1f} | "
              f"{r['compile_s']:.1f} | {r['seconds']:.3f} | {r['peak_rss_gib']:.2f} |", flush=True)
  print(f"device: {device}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
