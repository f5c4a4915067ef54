"""Input throughput: samples/s of each data source, in one process on one core.

  python bench/data.py                # the synthetic rows, ~30 s on a 2-core Xeon VM
  python bench/data.py --samples 10   # quicker, noisier

Prints one row per source: median and p90 wall ms per sample, CPU ms per sample (what the work costs
when the machine is shared; a pipeline row's counts its worker processes too), and samples/s from
the median wall time; then the synthetic world's
default sample (3 frames of 112x224 + a 128 px satellite) against its 50 ms budget
(docs/synthetic.md, Rendering).
Then the real loaders on the dataset fixtures, the full grain pipeline with and without worker
processes, and what the synthetic config's real train step consumes, to say by how much the input
outruns it.
"""

import argparse
import os
import pathlib
import platform
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")   # one core: what one grain worker gets
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench import timing  # noqa: E402
from satjax.data import synthetic  # noqa: E402

BUDGET_MS = 50.0  # a 3-frame 112x224 sample + 128 px satellite on one core (docs/synthetic.md)


def time_source(source, samples: int, warmup: int = 2) -> dict:
  """Time `source[i]` for i in [0, samples): wall and CPU ms per sample."""
  for i in range(warmup):
    source[(len(source) - 1 - i) % len(source)]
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
  return [(name, measured(lambda: time_source(
                   synthetic.SyntheticSource(split, 10_000, settings=settings),
                                              samples)))
          for name, split, settings in cases]


def measured(run) -> dict:
  """run() -> a row's numbers, or {"error": message}: one failing row does not lose the others."""
  try:
    return run()
  except Exception as e:  # noqa: BLE001 - any failure becomes the row's text
    return {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}


def real_loader_rows(samples: int) -> list[tuple[str, dict]]:
  """The real loaders on the dataset fixtures (tiny images: these rows time the parsing, geometry
  and satellite resampling, not full-size decoding). The fixtures are the repo's copies
  (tests/fixtures/datasets) unless SATJAX_DATASET_FIXTURES names another folder."""
  from satjax.data import kitti, nuscenes, oxford
  root = pathlib.Path(os.environ.get("SATJAX_DATASET_FIXTURES",
                                     REPO / "tests" / "fixtures" / "datasets"))
  cases = [
      ("kitti test1 (fixture, 1 view, sat 512)",
       lambda: kitti.CrossViewKitti(root / "kitti_cvl_mini", "test1")),
      ("oxford test1 (fixture, sat 512)",
       lambda: oxford.CrossViewOxford(root / "oxford_cvl_mini", "test1")),
      ("nuscenes (fixture, 2 cameras 1600x900)",   # needs nuscenes-devkit
       lambda: nuscenes.NuScenesSource(root / "nuscenes_mini", "v1.0-mini",
                                       cameras=("CAM_FRONT", "CAM_FRONT_LEFT"))),
  ]
  return [(name, measured(lambda: time_source(make(), samples))) for name, make in cases]


def cpu_seconds() -> float:
  """CPU seconds of this process (all its threads) and of its live descendants (grain's worker
  processes), from Linux's /proc; this process's alone where there is none. `process_time()`
  alone would leave the workers' work out of a pipeline row's CPU."""
  own = time.process_time()
  if not os.path.isdir("/proc/self"):
    return own
  parent, used, tick = {}, {}, os.sysconf("SC_CLK_TCK")
  for pid in (int(e) for e in os.listdir("/proc") if e.isdigit()):
    try:
      with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, ...
    except OSError:  # gone since the listing
      continue
    parent[pid] = int(fields[1])
    used[pid] = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
  children, todo = [], [os.getpid()]
  while todo:
    of = todo.pop()
    kids = [pid for pid, ppid in parent.items() if ppid == of]
    children += kids
    todo += kids
  return own + sum(used[pid] for pid in children)


def pipeline_rows(samples: int, batch_size: int = 8) -> list[tuple[str, dict]]:
  """The full grain pipeline over the synthetic train source, per sample, without and with
  multiprocessing (grain mp_prefetch workers)."""
  return [(f"pipeline synthetic B={batch_size}, {workers} workers",
           measured(lambda: pipeline_rate(workers, samples, batch_size))) for workers in (0, 2)]


def pipeline_rate(workers: int, samples: int, batch_size: int) -> dict:
  from satjax.data import pipeline
  config = pipeline.default_config()
  config.batch_size, config.num_workers = batch_size, workers
  ds = pipeline.build_dataset(synthetic.SyntheticSource("train", 10_000), config)
  it = iter(ds)
  next(it)  # start-up (worker processes, first batches)
  batches = max(2, samples // batch_size)
  t0, c0 = time.perf_counter(), cpu_seconds()
  for _ in range(batches):
    next(it)
  wall = (time.perf_counter() - t0) / (batches * batch_size) * 1e3
  cpu = (cpu_seconds() - c0) / (batches * batch_size) * 1e3
  return {"median_ms": wall, "p90_ms": float("nan"), "cpu_ms": cpu, "per_s": 1e3 / wall}


def train_step_rate() -> float:
  """Samples/s that the synthetic config's real train step consumes at the pipeline's shapes
  (B = 8, 3 x 112x224 ground, 128 px satellite; bench/train_step.py's `synthetic` row: the jitted,
  donated step train.py runs, with the BEV splat, correlation, every loss term and AdamW): the
  demand the input pipeline must exceed."""
  from bench import train_step
  return train_step.run_timed("synthetic", steps=3, dtype="float32")["examples_per_s"]


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--samples", type=timing.count, default=40, help="timed samples per row")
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
    if "error" in r:
      print(f"{name:50s} failed: {r['error']}")
      continue
    print(f"{name:50s} {r['median_ms']:10.1f} {r['p90_ms']:8.1f} {r['cpu_ms']:8.1f} "
          f"{r['per_s']:10.1f}")
  step = measured(lambda: {"per_s": train_step_rate()})
  pipelines = [r["per_s"] for name, r in rows if name.startswith("pipeline") and "error" not in r]
  if "error" in step or not pipelines:
    print(f"\ntrain step: {step.get('error', 'no pipeline row to compare with')}")
  else:
    best = max(pipelines)
    print(f"\ntrain step (configs/synthetic.py, B=8, 3x112x224 + sat 128): {step['per_s']:.1f} "
          f"samples/s; the pipeline delivers {best:.1f} samples/s = {best / step['per_s']:.1f}x "
          "what it consumes")
  default = rows[0][1]
  if "error" not in default:
    verdict = "within" if default["median_ms"] < BUDGET_MS else "OVER"
    print(f"\nbudget: 3-frame 112x224 + 128 px satellite = {default['median_ms']:.1f} ms wall "
          f"({default['cpu_ms']:.1f} ms CPU) per sample on one core vs {BUDGET_MS:.0f} ms: "
          f"{verdict} ({BUDGET_MS / default['median_ms']:.1f}x headroom)")


if __name__ == "__main__":
  main()
