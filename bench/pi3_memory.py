"""Where the Pi3 forward's resident memory goes, step by step, next to upstream PyTorch Pi3's.

  python bench/pi3_memory.py                          # Pi3-large 1x224², satjax's orders
  python bench/pi3_memory.py --rows=large_224_n1,large_224_n2 \\
      --torch_python=/path/to/torchenv/bin/python --upstream_dir=/path/to/Pi3

The other benches report a process's peak RSS as one number (ru_maxrss). This one says which step
sets it: a fresh process per (row, side, order) reads Linux's /proc/self/status after each step,
the resident set (VmRSS) split into anonymous and file-backed pages (code of the libraries), and
the high-water mark (VmHWM, what ru_maxrss reports). Random weights, as bench/pi3_vs_torch.py.

satjax's orders:
* build_first: the weights, then the forward's compile, then the forward (what pi3_forward.py and
  pi3_vs_torch.py measure, and what loading then calling a jitted forward does);
* compile_first: the compile from the weights' shapes first, the weights after;
* either with "+trim": glibc's `malloc_trim(0)` right after the compile, which hands the OS the heap
  XLA's compiler freed but glibc kept.
torch (with --torch_python): upstream's `Pi3()` built, then its forwards (bench/_torch_pi3_row.py).
"""

import ctypes
import json
import os
import sys

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402

ROWS = timing.PI3_ROWS
ORDERS = ("build_first", "build_first+trim", "compile_first", "compile_first+trim")
_ROWS = flags.DEFINE_list("rows", ["large_224_n1"], f"rows to run, of {list(ROWS)}")
_ORDERS = flags.DEFINE_list("orders", list(ORDERS), f"satjax's orders, of {list(ORDERS)}")
_TORCH_PYTHON = flags.DEFINE_string("torch_python", None, "a python with torch (and numpy, "
                                    "huggingface_hub); unset: the satjax side only")
_UPSTREAM_DIR = flags.DEFINE_string("upstream_dir", None, "an upstream Pi3 checkout (yyfz/Pi3)")
_THREADS = flags.DEFINE_integer("threads", 2, "cores every process is pinned to")
_ONE = flags.DEFINE_string("one", None, "internal: run one 'row:order' of satjax in this process")


def run_one(row: str, order: str) -> dict:
  import jax
  import numpy as np
  from bench import pi3_model

  jax.numpy.ones(()).block_until_ready()  # the CPU client up
  steps = {"client": timing.memory_gib()}
  _, B, N, H, W = ROWS[row]
  images = jax.ShapeDtypeStruct((B, N, H, W, 3), np.float32)
  built = None
  if order.startswith("build_first"):
    built = pi3_model.build(row, "float32")
    steps["weights built"] = timing.memory_gib()
  model, shapes = pi3_model.model_and_shapes(row, "float32")
  compiled = pi3_model.upstream_forward(model).lower(shapes, images).compile()
  steps["compiled"] = timing.memory_gib()
  if order.endswith("+trim"):
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    steps["malloc_trim(0)"] = timing.memory_gib()
  if built is None:
    built = pi3_model.build(row, "float32")
    steps["weights built"] = timing.memory_gib()
  _, params, x = built
  for _ in range(2):
    jax.block_until_ready(compiled(params, x))
  steps["two forwards"] = timing.memory_gib()
  return dict(steps=steps, params_gib=sum(a.nbytes for a in jax.tree.leaves(params)) / 2 ** 30)


def measure(row: str, side: str, cpus: list[int]) -> dict | str:
  if side == "torch":
    _, B, N, H, W = ROWS[row]
    from bench.pi3_model import upstream_dims
    spec = dict(row=row, B=B, N=N, H=H, W=W, runs=1, threads=_THREADS.value,
                upstream_dir=os.path.abspath(_UPSTREAM_DIR.value), dims=upstream_dims(ROWS[row][0]))
    r = timing.run_isolated(os.path.join(os.path.dirname(__file__), "_torch_pi3_row.py"),
                            [json.dumps(spec)], python=_TORCH_PYTHON.value, cpus=cpus)
    if isinstance(r, dict):  # its steps: built, then a warm-up and one timed forward
      r["steps"] = {"weights built": r["memory_built"], "two forwards": r["memory_end"]}
      r["params_gib"] = 4 * r["n_params"] / 2 ** 30  # float32
    return r
  return timing.run_isolated(__file__, [f"--one={row}:{side}"], cpus=cpus)


def main(argv):
  del argv
  if _ONE.value:
    row, order = _ONE.value.split(":")
    print(json.dumps(run_one(row, order)))
    return
  unknown = [r for r in _ROWS.value if r not in ROWS] + [o for o in _ORDERS.value
                                                         if o not in ORDERS]
  if unknown:
    raise app.UsageError(f"unknown rows or orders {unknown}; the rows are {list(ROWS)}, the "
                         f"orders {list(ORDERS)}")
  if _TORCH_PYTHON.value and not _UPSTREAM_DIR.value:
    raise app.UsageError("--torch_python needs --upstream_dir, an upstream Pi3 checkout")
  if not os.path.exists("/proc/self/status"):
    raise app.UsageError("this bench reads Linux's /proc/self/status")
  try:
    cpus = timing.first_cores(_THREADS.value)
  except ValueError as e:
    raise app.UsageError(str(e)) from None
  load = os.getloadavg()
  print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; pinned to cores {cpus}")
  print()
  print("| row | side | step | RSS GiB | anonymous GiB | file-backed GiB | high-water GiB |")
  print("|---|---|---|---|---|---|---|")
  sides = (["torch"] if _TORCH_PYTHON.value else []) + _ORDERS.value
  peaks, failures = {}, []
  for row in _ROWS.value:
    for side in sides:
      r = measure(row, side, cpus)
      if isinstance(r, str):
        failures.append(f"{row} {side} failed: {r}")
        continue
      for step, m in r["steps"].items():
        print(f"| {row} | {side} | {step} | {m['rss']:.2f} | {m['anon']:.2f} | {m['file']:.2f} | "
              f"{m['high_water']:.2f} |", flush=True)
      peaks[row, side] = r["steps"]["two forwards"]["high_water"], r["params_gib"]
  print()
  print("| row | side | weights GiB | peak GiB | peak / torch's |")
  print("|---|---|---|---|---|")
  for (row, side), (peak, weights) in peaks.items():
    torch = peaks.get((row, "torch"), (None,))[0]
    print(f"| {row} | {side} | {weights:.2f} | {peak:.2f} | "
          f"{'-' if torch is None else f'{peak / torch:.2f}'} |")
  print(f"\nload average at end: {os.getloadavg()[0]:.2f}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
