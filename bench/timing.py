"""What the benchmark scripts share: a median timer and a fresh process per row."""

import json
import os
import statistics
import subprocess
import sys
import time


def median_seconds(fn, runs: int) -> float:
  """Median wall time of `runs` calls of fn() after one warm-up call."""
  fn()
  times = []
  for _ in range(runs):
    t = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def run_isolated(script: str, args: list[str], xla_flags: str = "") -> dict | str:
  """Runs `script args` in a fresh process (so compile caches and peak RSS do not leak between
  rows) and returns the JSON dict it prints last, or the last line of its error output."""
  env = dict(os.environ)
  if xla_flags:
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags}".strip()
  out = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, env=env)
  if out.returncode:
    return (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1][:200]
  return json.loads(out.stdout.strip().splitlines()[-1])
