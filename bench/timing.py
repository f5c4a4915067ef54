"""What the benchmark scripts share: a median timer, a fresh process per row, the Pi3 forward rows.

Only the standard library: bench/_torch_pi3_row.py imports it in a torch environment too.
"""

import json
import os
import statistics
import subprocess
import sys
import time

PI3_ROWS = {  # name: (preset, B, N, H, W); bench/pi3_forward.py and bench/pi3_vs_torch.py
    "tiny": ("tiny", 1, 2, 56, 84),
    "large_224_n1": ("large", 1, 1, 224, 224),
    "large_224_n2": ("large", 1, 2, 224, 224),
    "large_280x504_n1": ("large", 1, 1, 280, 504),
}


def median_seconds(fn, runs: int) -> float:
  """Median wall time of `runs` calls of fn() after one warm-up call."""
  fn()
  times = []
  for _ in range(runs):
    t = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def run_isolated(script: str, args: list[str], xla_flags: str = "", python: str = sys.executable,
                 cpus: list[int] | None = None) -> dict | str:
  """Runs `python script args` in a fresh process (so compile caches and peak RSS do not leak
  between rows) and returns the JSON dict it prints last, or the last line of its error output.
  `cpus` pins the process to those cores (its CPU affinity, set before it starts)."""
  env = dict(os.environ)
  if xla_flags:
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags}".strip()
  pin = None if cpus is None else lambda: os.sched_setaffinity(0, cpus)
  out = subprocess.run([python, script, *args], capture_output=True, text=True, env=env,
                       preexec_fn=pin)
  if out.returncode:
    return (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1][:200]
  return json.loads(out.stdout.strip().splitlines()[-1])


def git_commit(path: str) -> str:
  """The short commit of the git checkout at path, or "? (not a git checkout)": a copy without
  .git inside some other repository is not reported as that repository's commit."""
  out = subprocess.run(["git", "-C", path, "rev-parse", "--show-toplevel", "--short", "HEAD"],
                       capture_output=True, text=True).stdout.split()
  if len(out) != 2 or os.path.realpath(out[0]) != os.path.realpath(path):
    return "? (not a git checkout)"
  return out[1]


def first_cores(n: int) -> list[int]:
  """The first n cores this process may use, to pin the measured processes to; ValueError if it
  may use fewer."""
  available = sorted(os.sched_getaffinity(0))
  if not 1 <= n <= len(available):
    raise ValueError(f"--threads={n}: this process may use {len(available)} cores")
  return available[:n]
