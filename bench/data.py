"""Input throughput: samples/s of each data source, in one process on one core.

  python bench/data.py                # the synthetic rows, ~30 s on a 2-core Xeon VM
  python bench/data.py --samples 10   # quicker, noisier

Prints one row per source: median and p90 wall ms per sample, CPU ms per sample (what the work costs
when the machine is shared), and samples/s from the median wall time; then the synthetic world's
default sample (3 frames of 112x224 + a 128 px satellite) against its 50 ms budget (SYNTHETIC.md).
Rows for the real loaders and for the full grain pipeline go in `real_loader_rows` and
`pipeline_rows` below.
"""

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")   # one core: what one grain worker gets
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from satjax.data import synthetic  # noqa: E402

BUDGET_MS = 50.0  # SYNTHETIC.md: a 3-frame 112x224 sample + 128 px satellite, one core


def time_source(source, samples: int, warmup: int = 2) -> dict:
  """Time `source[i]` for i in [0, samples): wall and CPU ms per sample."""
  for i in range(warmup):
    source[len(source) - 1 - i]
  wall, cpu = [], []
  for i in range(samples):
    t0, c0 = time.perf_counter(), time.process_time()
    source[i % len(source)]
    wall.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  wall, cpu = np.array(wall) * 1e3, np.array(cpu) * 1e3
  return {"median_ms": float(np.median(wall)), "p90_ms": float(np.percentile(wall, 90)),
          "cpu_ms": float(np.median(cpu)), "per_s": 1e3 / float(np.median(wall))}


def synthetic_rows(samples: int) -> list[tuple[str, dict]]:
  default = synthetic.SyntheticSettings()
  cases = [
      ("synthetic train 3x112x224 + sat 128", "train", default),
      ("synthetic test_cross_area 3x112x224 + sat 128", "test_cross_area", default),
      ("synthetic train 1x112x224 + sat 128", "train", synthetic.SyntheticSettings(num_frames=1)),
      ("synthetic train 3x224x448 + sat 256", "train",
       synthetic.SyntheticSettings(image_hw=(224, 448), sat_size=256)),
  ]
  return [(name, time_source(synthetic.SyntheticSource(split, 0, 10_000, settings), samples))
          for name, split, settings in cases]


def real_loader_rows(samples: int) -> list[tuple[str, dict]]:
  """TODO(loader owners): one row per real loader (KITTI, Oxford, nuScenes) on the fixtures or a
  dataset root, e.g. `("kitti (fixture)", time_source(kitti.KittiSource(...), samples))`; skip the
  row with a note when the data is absent."""
  return []


def pipeline_rows(samples: int) -> list[tuple[str, dict]]:
  """TODO(pipeline owner): the full grain pipeline (source -> transforms -> batch), with and without
  multiprocessing, per sample, and the train step's consumption rate for comparison."""
  return []


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--samples", type=int, default=40, help="timed samples per row")
  args = parser.parse_args()

  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
  except (OSError, StopIteration):
    pass
  load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
  print(f"machine: {cpu}, {os.cpu_count()} cores, load average {load:.2f}; numpy {np.__version__}")
  if load > (os.cpu_count() or 1) - 0.5:
    print("warning: the machine is busy; wall times are inflated, rerun when it is idle")
  print(f"{'source':50s} {'median ms':>10s} {'p90 ms':>8s} {'cpu ms':>8s} {'samples/s':>10s}")
  rows = synthetic_rows(args.samples) + real_loader_rows(args.samples) + pipeline_rows(args.samples)
  for name, r in rows:
    print(f"{name:50s} {r['median_ms']:10.1f} {r['p90_ms']:8.1f} {r['cpu_ms']:8.1f} "
          f"{r['per_s']:10.1f}")
  default = rows[0][1]
  verdict = "within" if default["median_ms"] < BUDGET_MS else "OVER"
  print(f"\nbudget: 3-frame 112x224 + 128 px satellite = {default['median_ms']:.1f} ms wall "
        f"({default['cpu_ms']:.1f} ms CPU) per sample on one core vs {BUDGET_MS:.0f} ms: {verdict} "
        f"({BUDGET_MS / default['median_ms']:.1f}x headroom)")


if __name__ == "__main__":
  main()
