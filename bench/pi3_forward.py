"""Pi3 forward benchmark: compile time, median forward time, GFLOP/s vs a matmul peak, peak RSS.

  python bench/pi3_forward.py                       # all rows, float32, a fresh process per row
  python bench/pi3_forward.py --dtypes=float32,bfloat16 --rows=large_224_n1
  python bench/pi3_forward.py --dtypes=bfloat16 --hold_as_read   # bf16 weights, cast once

FLOPs are the matmul/conv FLOPs of the analytic model in tests/fixtures/pi3/TIMINGS.md (2 per
multiply-add; softmax, norms and elementwise work not counted), so GFLOP/s compares with the
upstream PyTorch numbers there. The peak is a 2048x2048 float32 matmul timed in the same process.
Rows use random weights (speed does not depend on their values); peak RSS is the whole process's,
weights included, as in TIMINGS.md; on an accelerator "device peak GiB" is the most it held.
--hold_as_read holds the weights a 16-bit forward casts in that dtype
(`satjax.models.precision.cast_as_read`, once, in the build), as inference may.
"""

import json
import os
import resource
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402
from bench.pi3_model import build, upstream_forward  # noqa: E402

ROWS = timing.PI3_ROWS  # name: (preset, B, N, H, W)
_ROWS = flags.DEFINE_list("rows", list(ROWS), "rows to run")
_DTYPES = flags.DEFINE_list("dtypes", ["float32"], "compute dtypes")
_RUNS = flags.DEFINE_integer("runs", 5, "timed forwards per row (after one warm-up)")
_XLA_FLAGS = flags.DEFINE_string("xla_flags", "", "XLA_FLAGS for the row processes, e.g. "
                                  "--xla_cpu_use_xnnpack=true")
_HOLD = flags.DEFINE_bool("hold_as_read", False, "hold the weights in the dtype the forward reads "
                          "them in (precision.cast_as_read), not float32 cast on every forward")
_ONE = flags.DEFINE_string("one", None, "internal: run one 'row:dtype' in this process")


def block_flops(C: int, mlp: int, T: int, b: int) -> float:
  """One transformer block on b sequences of T tokens: qkv, proj, mlp and the two attention bmms."""
  return b * (2 * T * C * (4 * C + 2 * mlp) + 4 * T * T * C)


def pi3_flops(cfg, B: int, N: int, H: int, W: int) -> float:
  enc, p = cfg.encoder, cfg.encoder.patch_size
  P = (H // p) * (W // p)
  BN, T = B * N, cfg.dec_registers + P
  flops = 2 * BN * P * enc.width * 3 * p * p  # patch conv
  flops += enc.depth * block_flops(enc.width, enc.mlp_dim, 1 + enc.num_registers + P, BN)
  frame = block_flops(cfg.dec_width, cfg.dec_mlp_dim, T, BN)
  glob = block_flops(cfg.dec_width, cfg.dec_mlp_dim, N * T, B)
  flops += (cfg.dec_depth // 2) * (frame + glob)
  for head in (cfg.point_decoder, cfg.conf_decoder, cfg.camera_decoder):
    flops += 2 * BN * T * (2 * cfg.dec_width * head.width + head.width * head.out_dim)
    flops += head.depth * block_flops(head.width, head.mlp_dim, T, BN)
  # point + conf LinearPts3d
  flops += 2 * BN * P * (3 * cfg.point_decoder.out_dim + cfg.conf_decoder.out_dim) * p * p
  flops += 2 * BN * P * 6 * cfg.camera_decoder.out_dim ** 2  # camera head residual MLPs
  return flops


def run_one(row: str, dtype: str, runs: int, hold_as_read: bool = False) -> dict:
  import jax
  import jax.numpy as jnp

  a = jnp.ones((2048, 2048), jnp.float32)
  matmul = jax.jit(lambda x: x @ x)
  peak = 2 * 2048 ** 3 / timing.median_seconds(lambda: matmul(a).block_until_ready(), 10) / 1e9

  t = time.perf_counter()  # build: the model and its random weights, in memory
  model, params, images = build(row, dtype)
  if hold_as_read:
    from satjax.models import precision
    params = precision.cast_as_read(lambda p, x: model.apply({"params": p}, x), params, images)
  build_s = time.perf_counter() - t
  forward = upstream_forward(model)
  t = time.perf_counter()
  compiled = forward.lower(params, images).compile()
  compile_s = time.perf_counter() - t
  seconds = timing.median_seconds(lambda: jax.block_until_ready(compiled(params, images)), runs)
  preset, B, N, H, W = ROWS[row]
  gflop = pi3_flops(model.config, B, N, H, W) / 1e9
  return dict(row=row, dtype=dtype, preset=preset, N=N, HxW=f"{H}x{W}", build_s=build_s,
              n_params=sum(x.size for x in jax.tree.leaves(params)), compile_s=compile_s,
              forward_s=seconds, gflop=gflop, gflops=gflop / seconds, peak_gflops=peak,
              peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
              peak_device_gib=timing.peak_device_gib(), device=str(jax.devices()[0].device_kind),
              float32_matmul=str(jax.config.jax_default_matmul_precision or "default"))


def main(argv):
  del argv
  if _ONE.value:
    row, dtype = _ONE.value.split(":")
    print(json.dumps(run_one(row, dtype, _RUNS.value, _HOLD.value)))
    return
  load = os.getloadavg()  # other work on the machine skews every number: say so
  print("| preset | N | HxW | dtype | compile s | median fwd s | GFLOP | GFLOP/s | matmul peak GFLOP/s "
        "| % of peak | peak RSS GiB | device peak GiB |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|")
  device, failures = "?", []
  for dtype in _DTYPES.value:
    for row in _ROWS.value:
      r = timing.run_isolated(__file__, [f"--one={row}:{dtype}", f"--runs={_RUNS.value}",
                                         f"--hold_as_read={_HOLD.value}"], _XLA_FLAGS.value)
      if isinstance(r, str):
        print(f"| {row} | {dtype} | failed: {r} |")
        failures.append(f"{row} {dtype}: {r}")
        continue
      device = r["device"]
      print(f"| {r['preset']} | {r['N']} | {r['HxW']} | {dtype} | {r['compile_s']:.1f} | "
            f"{r['forward_s']:.4f} | {r['gflop']:.1f} | {r['gflops']:.0f} | {r['peak_gflops']:.0f} | "
            f"{100 * r['gflops'] / r['peak_gflops']:.0f}% | {r['peak_rss_gib']:.2f} | "
            f"{timing.gib(r['peak_device_gib'])} |", flush=True)
  print(f"device: {device}; XLA_FLAGS: '{_XLA_FLAGS.value}'; hold_as_read: {_HOLD.value}; "
        f"load average before: {load[0]:.2f}, after: {os.getloadavg()[0]:.2f}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
