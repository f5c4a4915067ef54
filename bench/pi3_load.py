"""Loading Pi3 from disk, then one forward: satjax against upstream PyTorch Pi3 in the same run.

  python bench/pi3_load.py --torch_python=/path/to/torchenv/bin/python \\
      --upstream_dir=/path/to/Pi3                         # Pi3-large, 2 alternations
  python bench/pi3_load.py --row=tiny --alternations=1    # no torch: the satjax sides only

The first run writes a random-weight checkpoint in upstream's format (key names, layouts, float32,
the normalisation buffers) to --workdir/<preset>/model.safetensors, and satjax's conversion of it
(`python -m satjax.models.convert`) to --workdir/<preset>/converted; later runs reuse both (3.6 GiB
each for Pi3-large). Then every measurement is a fresh process, the three sides alternated:

* torch: upstream's model built and the file loaded into it (`Pi3()`, then
  `safetensors.torch.load_model`: what `Pi3.from_pretrained` does), via bench/_torch_pi3_row.py;
* safetensors: satjax's training load (`satjax.models.convert.load_base`, onto one device) of the
  same file, as `init.pi3_checkpoint=model.safetensors` reads it;
* orbax: the same load of the conversion (`init.pi3_checkpoint=<folder>`: an Orbax restore).

Each reports the load's wall time, its peak RSS (ru_maxrss: the whole process), and the peak after
one warm-up and --runs forwards of the row's images (all four upstream outputs), so the last column
is a forward's whole peak with real loading. Both files sit in the page cache after the first
alternation, so later loads measure memory, not the disk. Processes are pinned to the first
--threads cores, as in bench/pi3_vs_torch.py.
"""

import json
import os
import resource
import statistics
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402
from bench.pi3_model import upstream_dims  # noqa: E402

ROWS = timing.PI3_ROWS
SIDES = ("torch", "safetensors", "orbax")
_TORCH_PYTHON = flags.DEFINE_string("torch_python", None, "a python with torch, numpy, "
                                    "huggingface_hub and safetensors; unset: satjax sides only")
_UPSTREAM_DIR = flags.DEFINE_string("upstream_dir", None, "an upstream Pi3 checkout (yyfz/Pi3)")
_ROW = flags.DEFINE_string("row", "large_224_n1", f"the forward's row, of {list(ROWS)}")
_WORKDIR = flags.DEFINE_string("workdir", "/tmp/satjax_bench_pi3_load",
                               "where the checkpoints are written once and read back")
_ALTERNATIONS = flags.DEFINE_integer("alternations", 2, "times the round of sides runs")
_RUNS = flags.DEFINE_integer("runs", 1, "timed forwards per process (after one warm-up)")
_THREADS = flags.DEFINE_integer("threads", 2, "cores every process is pinned to")
_ONE = flags.DEFINE_string("one", None, "internal: run one satjax side (or 'prepare') in "
                            "this process")


def config(preset: str):
  from satjax.models.pi3 import Pi3Config
  return getattr(Pi3Config, preset)()


def write_checkpoints(folder: str, preset: str) -> dict:
  """folder/model.safetensors (random weights, upstream's format) and folder/converted, unless they
  are there; returns the seconds each took to write."""
  import numpy as np
  from safetensors.numpy import save_file

  from satjax.models import convert

  path, converted = os.path.join(folder, "model.safetensors"), os.path.join(folder, "converted")
  seconds = {}
  if not os.path.isfile(path):
    os.makedirs(folder, exist_ok=True)
    t = time.perf_counter()
    rng = np.random.default_rng(0)
    tensors = {key: 0.02 * rng.standard_normal(shape, dtype=np.float32)
               for key, (_, shape) in convert.rename_table(config(preset)).items()}
    tensors |= {name: np.asarray(value, np.float32).reshape(1, 3, 1, 1)
                for name, value in convert.BUFFERS.items()}
    save_file(tensors, path + ".partial", metadata={"format": "pt"})
    os.replace(path + ".partial", path)
    seconds[path] = time.perf_counter() - t
  if not os.path.isfile(os.path.join(converted, "pi3_config.json")):
    t = time.perf_counter()
    convert.convert(path, converted, config(preset), overwrite=True)
    seconds[converted] = time.perf_counter() - t
  return seconds


def run_one(side: str, folder: str, row: str, runs: int) -> dict:
  import jax

  from bench import pi3_model
  from satjax.models import convert
  from satjax.models.pi3 import Pi3

  rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
  jax.devices()  # the client's own memory is no part of the load
  client_rss = rss()
  t = time.perf_counter()
  cfg = config(ROWS[row][0])
  one_device = jax.sharding.make_single_device_sharding(jax.devices()[0])
  target = jax.tree.map(lambda s: s.update(sharding=one_device), convert.param_shapes(cfg))
  path = os.path.join(folder, "model.safetensors" if side == "safetensors" else "converted")
  params = jax.block_until_ready(convert.load_base(path, cfg, target))
  load_s, load_rss = time.perf_counter() - t, rss()
  forward = pi3_model.upstream_forward(Pi3(cfg))
  images = pi3_model.images(row)
  seconds = timing.median_seconds(lambda: jax.block_until_ready(forward(params, images)), runs)
  return dict(side=side, build_s=load_s, client_rss_gib=client_rss, build_rss_gib=load_rss,
              forward_s=seconds, peak_rss_gib=rss(),
              n_params=sum(x.size for x in jax.tree.leaves(params)))


def measure(side: str, folder: str, cpus: list[int]) -> dict | str:
  t = time.perf_counter()
  if side == "torch":
    preset, B, N, H, W = ROWS[_ROW.value]
    spec = dict(row=_ROW.value, B=B, N=N, H=H, W=W, runs=_RUNS.value, threads=_THREADS.value,
                upstream_dir=os.path.abspath(_UPSTREAM_DIR.value), dims=upstream_dims(preset),
                checkpoint=os.path.join(folder, "model.safetensors"))
    r = timing.run_isolated(os.path.join(os.path.dirname(__file__), "_torch_pi3_row.py"),
                            [json.dumps(spec)], python=_TORCH_PYTHON.value, cpus=cpus)
  else:
    r = timing.run_isolated(__file__, [f"--one={side}", f"--workdir={_WORKDIR.value}",
                                       f"--row={_ROW.value}", f"--runs={_RUNS.value}"], cpus=cpus)
  if isinstance(r, dict):
    r["process_s"] = time.perf_counter() - t
  return r


def main(argv):
  del argv
  if _ROW.value not in ROWS:
    raise app.UsageError(f"unknown row {_ROW.value!r}; the rows are {list(ROWS)}")
  folder = os.path.join(_WORKDIR.value, ROWS[_ROW.value][0])
  if _ONE.value == "prepare":
    print(json.dumps(write_checkpoints(folder, ROWS[_ROW.value][0])))
    return
  if _ONE.value:
    print(json.dumps(run_one(_ONE.value, folder, _ROW.value, _RUNS.value)))
    return
  if _TORCH_PYTHON.value and not _UPSTREAM_DIR.value:
    raise app.UsageError("--torch_python needs --upstream_dir, an upstream Pi3 checkout")
  try:
    cpus = timing.first_cores(_THREADS.value)
  except ValueError as e:
    raise app.UsageError(str(e)) from None
  # Written in a process of its own: this one imports no jax, so it forks its measurements safely.
  written = timing.run_isolated(__file__, ["--one=prepare", f"--workdir={_WORKDIR.value}",
                                           f"--row={_ROW.value}"])
  if isinstance(written, str):
    raise SystemExit(f"writing the checkpoints failed: {written}")
  for what, seconds in written.items():
    print(f"wrote {what} in {seconds:.0f} s")
  sides = SIDES if _TORCH_PYTHON.value else SIDES[1:]

  load = os.getloadavg()
  print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; pinned to cores {cpus}; "
        f"row {_ROW.value}")
  if _TORCH_PYTHON.value:
    print(f"torch: {_TORCH_PYTHON.value}; upstream: {_UPSTREAM_DIR.value} at "
          f"{timing.git_commit(_UPSTREAM_DIR.value)}")
  print()
  print("| side | alt | load s | RSS after load GiB | forward s | peak RSS GiB | process s |")
  print("|---|---|---|---|---|---|---|")
  results = {side: [] for side in sides}
  failures = []
  for alt in range(1, _ALTERNATIONS.value + 1):
    for side in sides:
      r = measure(side, folder, cpus)
      if isinstance(r, str):
        failures.append(f"{side} alt {alt} failed: {r}")
        print(f"| {side} | {alt} | failed | | | | |", flush=True)
        continue
      results[side].append(r)
      print(f"| {side} | {alt} | {r['build_s']:.2f} | {r['build_rss_gib']:.2f} | "
            f"{r['forward_s']:.3f} | {r['peak_rss_gib']:.2f} | {r['process_s']:.1f} |", flush=True)

  print()
  print("| side | params | median load s | load / torch | median peak RSS GiB | peak / torch |")
  print("|---|---|---|---|---|---|")
  med = lambda side, key: statistics.median(r[key] for r in results[side])
  for side, rs in results.items():
    if not rs:
      continue
    vs_torch = lambda key: (f"{med(side, key) / med('torch', key):.2f}"
                            if results.get("torch") else "-")
    print(f"| {side} | {rs[0]['n_params']} | {med(side, 'build_s'):.2f} | {vs_torch('build_s')} | "
          f"{med(side, 'peak_rss_gib'):.2f} | {vs_torch('peak_rss_gib')} |")
  print(f"\nload average at end: {os.getloadavg()[0]:.2f}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
