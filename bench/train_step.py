"""The train step: steps/s, examples/s, compile time, peak RSS, % of the matmul peak; per-device memory.

  python bench/train_step.py                       # every row, a fresh process each
  python bench/train_step.py --rows=synthetic,memory_large_8x1 --steps=5
  python bench/train_step.py --rows=memory_large_1x1_n1_remat --dtype=bfloat16

Timed rows run `satjax.trainer`'s real train step (the jitted, donated, sharded one `train.py`
runs: forward, loss, backward of the live groups, AdamW) on one device, on batches from the synthetic
world at the row's sizes, stage 1 (the paper's frozen ground Pi3 is not differentiated). The FLOPs
are those of the compiled step (XLA's cost analysis); the matmul peak is a square matmul in the
row's dtype (bf16 operands summed in float32, as the model's GEMMs; 2048 wide on CPU, 8192 on an
accelerator) timed in the same process, so "% of peak" compares like with like on any machine.
"device peak GiB" is the most an accelerator held during the row (jax's count; "-" on the CPU,
whose arrays are in the peak RSS).
On a card whose dense bf16 peak is known (`timing.BF16_PEAK_TFLOPS`), a bf16 row also gets its
utilisation of that peak: MFU for a row without remat (the compiled FLOPs are the model's), HFU for
a remat row (they include the recomputed forward). `large_224_b8_n3_remat` is a card's row (B = 8,
N = 3: 24x the tokens of the CPU's large rows), not in the default set.

--dtype is Pi3's compute dtype in every row: float32 by default, as the tables in bench/RESULTS.md
were measured; bfloat16 is what configs/kitti.py, nuscenes.py and oxford.py train Pi3-large in
(the frozen ground Pi3 then held in bf16, satjax.trainer).

Memory rows lower and compile the large preset's step on 8 fake CPU devices without allocating it
(`trainer.lower_train_step`) and read the per-device memory from `memory_analysis()` for a data-
parallel (8, 1) and a fully sharded (1, 8) mesh: what one device of an 8-GPU or TPU host needs; and
for the smallest step (B = 1, N = 1) on one device, with and without remat: what a single card (or
this machine, before a timed large row is worth trying) needs.
"""

import json
import os
import resource
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402

# name: (model preset, batch, views, (H, W), satellite px, remat)
TIMED = {
    "synthetic": ("synthetic", 8, 3, (112, 224), 128, False),
    "large_224_n1": ("large", 1, 1, (224, 224), 224, False),
    "large_224_n1_remat": ("large", 1, 1, (224, 224), 224, True),
    "large_224_n2_remat": ("large", 1, 2, (224, 224), 224, True),
    "large_224_n3_remat": ("large", 1, 3, (224, 224), 224, True),
    "large_224_b8_n3_remat": ("large", 8, 3, (224, 224), 224, True),
}
# name: (mesh (data, fsdp), batch, views, remat); the large preset at 224 px
MEMORY = {
    "memory_large_8x1": ((8, 1), 8, 3, True),
    "memory_large_1x8": ((1, 8), 8, 3, True),
    "memory_large_1x1_n1": ((1, 1), 1, 1, False),
    "memory_large_1x1_n1_remat": ((1, 1), 1, 1, True),
}
DEFAULT_ROWS = [r for r in TIMED if r != "large_224_b8_n3_remat"] + list(MEMORY)
_ROWS = flags.DEFINE_list("rows", DEFAULT_ROWS, "rows to run")
_STEPS = flags.DEFINE_integer("steps", 5, "timed steps per row (after one warm-up)", lower_bound=1)
_ONE = flags.DEFINE_string("one", None, "internal: run one row in this process")
_DTYPE = flags.DEFINE_enum("dtype", "float32", ["float32", "bfloat16"], "Pi3's compute dtype")


def _config(preset: str, batch: int, views: int, hw, sat: int, remat: bool, dtype: str):
  from configs import kitti, synthetic
  if preset == "synthetic":
    c = synthetic.get_config()
    c.init.pi3_checkpoint = ""  # random weights: speed does not depend on them
  else:
    c = kitti.get_config()
    c.init.pi3_checkpoint = ""
    c.model.pi3.remat = remat
    c.model.satellite_input_size = sat
    c.data.meters_per_pixel = 0.8
    c.train_data = {"synthetic": dict(kind="synthetic", args=dict(split="train", num_samples=64))}
  c.data.batch_size, c.data.num_views, c.data.min_views = batch, views, views
  c.data.image_size, c.data.satellite_size = hw, sat
  settings = dict(image_hw=hw, num_frames=max(views, 1), sat_size=sat,
                  meters_per_pixel=c.data.meters_per_pixel)
  c.train_data = {"synthetic": dict(kind="synthetic", args=dict(split="train", num_samples=64,
                                                                settings=settings))}
  c.model.pi3.compute_dtype = dtype
  c.mesh_shape = (1, 1)
  return c


def matmul_peak_gflops(dtype: str) -> float:
  import jax
  import jax.numpy as jnp
  n = 2048 if jax.devices()[0].platform == "cpu" else 8192
  a = jax.random.normal(jax.random.key(0), (n, n), dtype)
  f = jax.jit(lambda x: jax.lax.dot(x, x, preferred_element_type=jnp.float32))
  s = timing.median_seconds(lambda: f(a).block_until_ready(), 5)
  return 2 * n ** 3 / s / 1e9


def run_timed(name: str, steps: int, dtype: str | None = None) -> dict:
  """One TIMED row in this process; dtype: Pi3's compute dtype, default --dtype's (read only here,
  so a caller that parses no flags passes it)."""
  import jax
  from satjax import trainer

  dtype = _DTYPE.value if dtype is None else dtype
  preset, batch, views, hw, sat, remat = TIMED[name]
  c = _config(preset, batch, views, hw, sat, remat, dtype)
  setup = trainer.make_setup(c, 1000)
  state, frozen = trainer.init_state(setup, c)
  batch_arrays, shapes = trainer.first_batch(c, setup.mesh)
  t = time.perf_counter()
  compiled = trainer.jit_train_step(setup, setup.optim.stages[0][0], shapes).lower(
      setup.state_shapes, setup.frozen_shapes, shapes).compile()
  compile_s = time.perf_counter() - t
  flops = float(compiled.cost_analysis().get("flops", float("nan")))
  holder = [state]

  def step():
    holder[0], metrics = compiled(holder[0], frozen, batch_arrays)
    jax.block_until_ready(metrics)

  seconds = timing.median_seconds(step, steps)
  peak = matmul_peak_gflops(dtype)
  n = lambda tree: sum(x.size for x in jax.tree.leaves(tree)) / 1e6
  return dict(row=name, B=batch, N=views, HxW=f"{hw[0]}x{hw[1]}", S=sat, remat=remat,
              compile_s=compile_s, step_s=seconds, steps_per_s=1 / seconds,
              examples_per_s=batch / seconds, gflop=flops / 1e9,
              pct_peak=100 * flops / seconds / 1e9 / peak, peak_gflops=peak,
              utilisation=timing.utilisation(jax.devices()[0].device_kind, dtype,
                                             remat, flops / seconds / 1e9),
              trainable_m=n(state.params), frozen_m=n(frozen),
              peak_rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
              peak_device_gib=timing.peak_device_gib(), device=jax.devices()[0].device_kind)


def run_memory(name: str) -> dict:
  import jax
  from satjax import sharding, trainer
  mesh_shape, batch, views, remat = MEMORY[name]
  c = _config("large", batch, views, (224, 224), 224, remat, _DTYPE.value)
  c.mesh_shape = mesh_shape
  mesh = sharding.make_mesh(mesh_shape)
  t = time.perf_counter()
  compiled = trainer.lower_train_step(c, mesh=mesh).compile()
  m = compiled.memory_analysis()
  gib = lambda b: b / 2 ** 30
  return dict(row=name, mesh=list(mesh_shape), B=batch, N=views, remat=remat,
              compile_s=time.perf_counter() - t,
              argument_gib=gib(m.argument_size_in_bytes), output_gib=gib(m.output_size_in_bytes),
              temp_gib=gib(m.temp_size_in_bytes), alias_gib=gib(m.alias_size_in_bytes),
              total_gib=gib(m.argument_size_in_bytes + m.output_size_in_bytes
                            + m.temp_size_in_bytes - m.alias_size_in_bytes),
              devices=jax.device_count())


def main(argv):
  del argv
  if _ONE.value:
    row = _ONE.value
    print(json.dumps(run_memory(row) if row in MEMORY else run_timed(row, _STEPS.value)))
    return
  unknown = [r for r in _ROWS.value if r not in TIMED and r not in MEMORY]
  if unknown:  # else skipped without a word: a typo ran nothing and exited 0
    raise app.UsageError(f"unknown rows {unknown}; the rows are {list(TIMED) + list(MEMORY)}")
  load = os.getloadavg()[0]
  device, failures = "?", []
  timed = [r for r in _ROWS.value if r in TIMED]
  if timed:
    print("| row | B | N | HxW | sat px | remat | compile s | step s | steps/s | examples/s | "
          "GFLOP/step | % of matmul peak | of the card's bf16 peak | peak RSS GiB | "
          "device peak GiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
  for row in timed:
    r = timing.run_isolated(__file__, [f"--one={row}", f"--steps={_STEPS.value}",
                                       f"--dtype={_DTYPE.value}"])
    if isinstance(r, str):
      print(f"| {row} | failed: {r} |", flush=True)
      failures.append(f"{row}: {r}")
      continue
    print(f"| {row} | {r['B']} | {r['N']} | {r['HxW']} | {r['S']} | {r['remat']} | "
          f"{r['compile_s']:.1f} | {r['step_s']:.3f} | {r['steps_per_s']:.2f} | "
          f"{r['examples_per_s']:.1f} | {r['gflop']:.1f} | {r['pct_peak']:.0f}% "
          f"(of {r['peak_gflops']:.0f}) | {r['utilisation']} | {r['peak_rss_gib']:.2f} | "
          f"{timing.gib(r['peak_device_gib'])} |", flush=True)
    device = r["device"]
  memory = [r for r in _ROWS.value if r in MEMORY]
  if memory:
    print("\n| large step, 224 px | mesh (data, fsdp) | B | N | remat | per-device GiB "
          "(args + out + temp - aliased) | args | temp | compile s |")
    print("|---|---|---|---|---|---|---|---|---|")
  for row in memory:
    r = timing.run_isolated(__file__, [f"--one={row}", f"--dtype={_DTYPE.value}"],
                            xla_flags="--xla_force_host_platform_device_count=8")
    if isinstance(r, str):
      print(f"| {row} | failed: {r} |", flush=True)
      failures.append(f"{row}: {r}")
      continue
    print(f"| {row} | {tuple(r['mesh'])} | {r['B']} | {r['N']} | {r['remat']} | "
          f"{r['total_gib']:.2f} | {r['argument_gib']:.2f} | "
          f"{r['temp_gib']:.2f} | {r['compile_s']:.1f} |", flush=True)
  print(f"Pi3 compute dtype {_DTYPE.value}; timed rows on {device}; load average at start: "
        f"{load:.2f}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
