"""Pi3 forward, satjax against upstream PyTorch Pi3 (yyfz/Pi3) in the same run, row by row.

  python bench/pi3_vs_torch.py --torch_python=/path/to/torchenv/bin/python \\
      --upstream_dir=/path/to/Pi3                     # the three large rows, 2 alternations
  python bench/pi3_vs_torch.py --torch_python=... --upstream_dir=... \\
      --rows=tiny --alternations=1 --runs=2         # a quick check, both sides
  python bench/pi3_vs_torch.py --rows=tiny            # no torch python: the satjax side only
  python bench/pi3_vs_torch.py --torch_python=... --upstream_dir=... --dtype=bfloat16

Every measurement is a fresh process: in each alternation, each row runs upstream torch
(bench/_torch_pi3_row.py under --torch_python, the upstream checkout on its sys.path), then satjax
(bench/pi3_forward.py --one), and the alternation repeats --alternations times, so slow spells of a
shared machine fall on both sides. torch is never imported in this process nor in satjax's.

Each process builds the model with random weights in float32 (torch: upstream's `Pi3()`, its own
init, `eval()` under `inference_mode`; the tiny row: upstream's classes at Pi3Config.tiny's sizes,
see bench/_torch_pi3_row.py), times a 2048x2048 float32 matmul in the same process (GFLOP/s), the
build (model construction and weights in memory; satjax's compile is its own column), then one
untimed warm-up forward and the median of --runs forwards (satjax returns the four outputs upstream
returns), and reports its peak RSS (ru_maxrss, the whole process, weights included). satjax's build
is Pi3(cfg), its parameter shapes (a trace of its init) and numpy's uniform RNG per leaf, drawn
into the buffers the jax arrays then are (as the safetensors loader reads into them); torch's is
upstream's eager init.

--dtype=bfloat16 computes in bfloat16 on both sides, weights kept in float32: satjax's
`compute_dtype`, torch's `torch.autocast("cpu", dtype=torch.bfloat16)` around upstream's forward.
Upstream turns autocast off for its heads with `device_type="cuda"`, which leaves CPU autocast on,
so bench/_torch_pi3_row.py turns it off around the three heads' modules: float32 heads on both
sides, as upstream runs them on GPU. With --hold_as_read satjax holds the weights its forward casts
in bfloat16, cast once before timing (torch's autocast casts them on every forward).

On a machine with a CUDA GPU both sides run there (jax takes it as its default device; the torch
side moves upstream's model and the images to it and synchronizes every timed call): the RSS
columns are then the host's and "device peak GiB" the card's. torch's float32 matmuls there are
full float32 unless told otherwise, while jax's default precision may use TF32: the line under the
tables names both settings, and float32 rows compare like with like only where they agree.

Threads: both processes are pinned (CPU affinity, set before they start) to the same first
--threads cores of this one's; torch also gets `torch.set_num_threads(--threads)`, and XLA:CPU
sizes its thread pool from the affinity mask (one tf_XLAEigen thread per allowed core). With
--threads equal to the machine's core count both see every core. torch's OpenMP threads suffer far
more than XLA's pool from a core that other work holds: on a busy 2-core VM (load 3) the tiny
forward went from ~15 ms at --threads=1 to ~1 s at --threads=2. Run the large rows on a quiet
machine; the table says the load.
"""

import json
import os
import statistics
import sys
import time

from absl import app, flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root
from bench import timing  # noqa: E402
from bench.pi3_model import upstream_dims  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROWS = timing.PI3_ROWS  # name: (preset, B, N, H, W), as bench/pi3_forward.py
_TORCH_PYTHON = flags.DEFINE_string("torch_python", None, "a python with torch (and numpy, "
                                    "huggingface_hub); unset: the satjax side only")
_UPSTREAM_DIR = flags.DEFINE_string("upstream_dir", None, "an upstream Pi3 checkout (yyfz/Pi3)")
_ROWS = flags.DEFINE_list("rows", ["large_224_n1", "large_224_n2", "large_280x504_n1"],
                          f"rows to run, of {list(ROWS)}")
_ALTERNATIONS = flags.DEFINE_integer("alternations", 2, "times the whole torch/satjax round runs",
                                     lower_bound=1)
_RUNS = flags.DEFINE_integer("runs", 5, "timed forwards per process (after one warm-up)",
                             lower_bound=1)
_THREADS = flags.DEFINE_integer("threads", 2, "cores both processes are pinned to")
_DTYPE = flags.DEFINE_enum("dtype", "float32", ["float32", "bfloat16"],
                           "compute dtype of both sides (weights stay float32)")
_HOLD = flags.DEFINE_bool("hold_as_read", False, "satjax holds the weights in the dtype its "
                          "forward reads them in (bench/pi3_forward.py --hold_as_read)")


def measure(side: str, row: str, cpus: list[int], dims: dict | None) -> dict | str:
  """One fresh process of `side` ("torch" or "satjax") on `row`, with its wall time."""
  t = time.perf_counter()
  if side == "torch":
    _, B, N, H, W = ROWS[row]
    spec = dict(row=row, B=B, N=N, H=H, W=W, runs=_RUNS.value, threads=_THREADS.value,
                upstream_dir=os.path.abspath(_UPSTREAM_DIR.value), dims=dims, dtype=_DTYPE.value)
    r = timing.run_isolated(os.path.join(HERE, "_torch_pi3_row.py"), [json.dumps(spec)],
                            python=_TORCH_PYTHON.value, cpus=cpus)
  else:
    r = timing.run_isolated(os.path.join(HERE, "pi3_forward.py"),
                            [f"--one={row}:{_DTYPE.value}", f"--runs={_RUNS.value}",
                             f"--hold_as_read={_HOLD.value}"], cpus=cpus)
  if isinstance(r, dict):
    r["process_s"] = time.perf_counter() - t
  return r


def fmt(r: dict | str | None, key: str, spec: str) -> str:
  """A cell: r[key] formatted, or "-" for a failed or absent side and for no value (None)."""
  return format(r[key], spec) if isinstance(r, dict) and r[key] is not None else "-"


def main(argv):
  del argv
  unknown = [r for r in _ROWS.value if r not in ROWS]
  if unknown:
    raise app.UsageError(f"unknown rows {unknown}; the rows are {list(ROWS)}")
  if _TORCH_PYTHON.value and not _UPSTREAM_DIR.value:
    raise app.UsageError("--torch_python needs --upstream_dir, an upstream Pi3 checkout")
  try:
    cpus = timing.first_cores(_THREADS.value)
  except ValueError as e:
    raise app.UsageError(str(e)) from None
  dims = {row: upstream_dims(ROWS[row][0]) for row in _ROWS.value} if _TORCH_PYTHON.value else {}

  load = os.getloadavg()  # other work on the machine skews every number: say so
  print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; both sides pinned to "
        f"cores {cpus} (--threads={_THREADS.value}); compute dtype {_DTYPE.value}; "
        f"satjax weights held as read: {_HOLD.value}; "
        f"XLA_FLAGS: '{os.environ.get('XLA_FLAGS', '')}'")
  if _TORCH_PYTHON.value:
    print(f"torch: {_TORCH_PYTHON.value}; upstream: {_UPSTREAM_DIR.value} at "
          f"{timing.git_commit(_UPSTREAM_DIR.value)}")
  else:
    print("no --torch_python: the torch columns stay empty")
  print()
  print("| row | alt | torch s | satjax s | satjax/torch | torch matmul GFLOP/s | "
        "satjax matmul GFLOP/s | torch RSS GiB | satjax RSS GiB | torch build s | satjax build s | "
        "satjax compile s | torch process s | satjax process s | device peak GiB torch / satjax |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
  results = {row: [] for row in _ROWS.value}  # (torch, satjax) per alternation
  failures = []
  for alt in range(1, _ALTERNATIONS.value + 1):
    for row in _ROWS.value:
      t = measure("torch", row, cpus, dims[row]) if _TORCH_PYTHON.value else None
      s = measure("satjax", row, cpus, None)
      for side, r in (("torch", t), ("satjax", s)):
        if isinstance(r, str):
          failures.append(f"{row} alt {alt} {side} failed: {r}")
      results[row].append((t, s))
      ratio = (f"{s['forward_s'] / t['forward_s']:.3f}"
               if isinstance(t, dict) and isinstance(s, dict) else "-")
      print(f"| {row} | {alt} | {fmt(t, 'forward_s', '.4f')} | {fmt(s, 'forward_s', '.4f')} | "
            f"{ratio} | {fmt(t, 'peak_gflops', '.0f')} | {fmt(s, 'peak_gflops', '.0f')} | "
            f"{fmt(t, 'peak_rss_gib', '.2f')} | {fmt(s, 'peak_rss_gib', '.2f')} | "
            f"{fmt(t, 'build_s', '.2f')} | {fmt(s, 'build_s', '.2f')} | "
            f"{fmt(s, 'compile_s', '.2f')} | {fmt(t, 'process_s', '.1f')} | "
            f"{fmt(s, 'process_s', '.1f')} | {fmt(t, 'peak_device_gib', '.2f')} / "
            f"{fmt(s, 'peak_device_gib', '.2f')} |", flush=True)

  print()
  print("| row | params torch / satjax | median torch s | median satjax s | "
        "RSS satjax/torch (medians) | satjax/torch (ratio of medians) |")
  print("|---|---|---|---|---|---|")
  for row, pairs in results.items():
    t = [p[0] for p in pairs if isinstance(p[0], dict)]
    s = [p[1] for p in pairs if isinstance(p[1], dict)]
    med = lambda rs, key: statistics.median(r[key] for r in rs) if rs else None
    tf, sf, tr, sr = (med(t, "forward_s"), med(s, "forward_s"), med(t, "peak_rss_gib"),
                      med(s, "peak_rss_gib"))
    params = f"{t[0]['n_params'] if t else '-'} / {s[0]['n_params'] if s else '-'}"
    both = tf is not None and sf is not None
    print(f"| {row} | {params} | {'-' if tf is None else f'{tf:.4f}'} | "
          f"{'-' if sf is None else f'{sf:.4f}'} | {f'{sr / tr:.2f}' if both else '-'} | "
          f"{f'**{sf / tf:.3f}**' if both else '-'} |")
  first = lambda side, key: next((p[side][key] for ps in results.values() for p in ps
                                  if isinstance(p[side], dict)), "-")
  print()
  print(f"torch {first(0, 'torch')} on {first(0, 'device')} (float32 matmul precision "
        f"{first(0, 'float32_matmul')}); satjax on {first(1, 'device')} (jax's default matmul "
        f"precision {first(1, 'float32_matmul')}); load average at end: {os.getloadavg()[0]:.2f}")
  timing.exit_on_failures(failures)


if __name__ == "__main__":
  app.run(main)
