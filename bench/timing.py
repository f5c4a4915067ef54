"""What the benchmark scripts share: a median timer, a fresh process per row, the Pi3 forward rows,
the cards' bf16 peaks.

Only the standard library: bench/_torch_pi3_row.py imports it in a torch environment too.
"""

import argparse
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

# Dense (not sparse) bf16 tensor-core peak in TFLOP/s by device_kind, the first name the kind
# contains: the vendors' datasheet figures that MFU is quoted against.
BF16_PEAK_TFLOPS = (
    ("H100 PCIe", 756.0), ("H100 NVL", 835.5), ("H200 NVL", 835.5), ("H100", 989.4),
    ("H200", 989.4), ("A100", 312.0), ("L40S", 362.1), ("L40", 181.0),
    ("TPU v4", 275.0), ("TPU v5 lite", 197.0), ("TPU v6 lite", 918.0),
)


def utilisation(device_kind: str, dtype: str, remat: bool, gflop_per_s: float) -> str:
  """"MFU 41%" / "HFU 47%" of the card's bf16 peak; "–" if not bf16 or the card is not listed."""
  peak = next((p for name, p in BF16_PEAK_TFLOPS if name in device_kind), None)
  if peak is None or dtype != "bfloat16":
    return "–"
  return f"{'HFU' if remat else 'MFU'} {100 * gflop_per_s / (1e3 * peak):.0f}%"


def peak_device_gib() -> float | None:
  """The most memory jax's first device has held in this process, GiB; None where the device
  keeps no count (the CPU: its arrays are in the process's RSS)."""
  import jax
  stats = jax.devices()[0].memory_stats()
  return stats["peak_bytes_in_use"] / 2 ** 30 if stats and "peak_bytes_in_use" in stats else None


def memory_gib() -> dict[str, float]:
  """This process's resident memory now, GiB, from Linux's /proc/self/status: "rss" (VmRSS), its
  "anon" and "file" parts (RssAnon, RssFile: heap and maps; the libraries' code), "high_water"
  (VmHWM: the most so far, what ru_maxrss reports). Empty where there is no such file."""
  keys = {"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file", "VmHWM": "high_water"}
  if not os.path.exists("/proc/self/status"):
    return {}
  with open("/proc/self/status") as f:
    fields = dict(line.split(":", 1) for line in f if ":" in line)
  return {name: int(fields[key].split()[0]) / 2 ** 20 for key, name in keys.items()}  # kB


def gib(x: float | None) -> str:
  """A table cell: GiB to two places, or "-" for no count."""
  return "-" if x is None else f"{x:.2f}"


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


def count(text: str) -> int:
  """argparse type of a count flag: an integer >= 1 (0 gave a table of NaN or an empty median)."""
  value = int(text)
  if value < 1:
    raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
  return value


def exit_on_failures(failures: list[str]) -> None:
  """After a bench's tables: prints each failed measurement and exits 1 if there was one."""
  for f in failures:
    print(f)
  if failures:
    sys.exit(1)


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
