"""The point-cloud protocols' metrics (`satjax.metrics`) on a batch of synthetic scenes.

  python bench/pointcloud.py                  # 8 scenes of 2 x 112x224, 3 repeats (4-10 min)
  python bench/pointcloud.py --scenes=2 --repeats=1 --image=56,112

The scenes are `test_cross_area` samples of the synthetic world; each has its ground-truth cloud
(every pixel with depth) and the three predictions the `pointcloud` protocol scores (one aligned
rigidly, two by Sim(3)): the truth moved, scaled and with noise. Three ways to score them,
alternated in one process `--repeats` times:

  per row, scene by scene     reconstruction_metrics for every (scene, row): the GT's tree and
                              normals again for each row
  rows together, scene by scene   scene_reconstruction_metrics per scene
  rows together, scenes in threads   batch_reconstruction_metrics (what `evaluate` runs)

Prints the median seconds per batch, the ratio to the first row, and whether every row's numbers
equal the first's to the bit. A second table scores the batch as `pointcloud` and `ablation`
together (their three rows each, "Ours" in both), alternated the same way:

  apart              each protocol's batch_reconstruction_metrics on its own
  sharing a memo     the two calls with one memo per scene (what `evaluate` runs): the GT's tree
                     and normals once, "Ours" measured once
"""

import argparse
import os
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script
from bench import timing  # noqa: E402
from satjax import metrics  # noqa: E402
from satjax.data import synthetic  # noqa: E402

ROWS = {"Ours": (1.1, False), "Ours, GT scale": (0.3, True), "Pi3, GT scale": (0.25, True)}
ABLATION_ROWS = {"w/o Sat": (1.3, False), "w/o Correction": (1.05, False)}  # and "Ours"


def world_points(sample: dict) -> tuple[np.ndarray, np.ndarray]:
  """((N, H, W, 3) world points, (N, H, W) valid) from a sample's depth and cameras."""
  depth = np.asarray(sample["depth"], np.float64)
  N, H, W = depth.shape
  u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)  # continuous pixel centres
  pixels = np.stack([u, v, np.ones_like(u)], -1)  # (H, W, 3)
  out = np.empty((N, H, W, 3))
  for i in range(N):
    rays = pixels @ np.linalg.inv(np.asarray(sample["intrinsics"][i], np.float64)).T
    pose = np.asarray(sample["cam_to_world"][i], np.float64)
    out[i] = (rays * depth[i, ..., None]) @ pose[:3, :3].T + pose[:3, 3]
  return out, depth > 0


def scenes(count: int, image_hw: tuple[int, int], views: int) -> list:
  """[(rows, gt, mask)]: each row (both protocols') the truth under its own similarity, plus 2 %
  noise."""
  source = synthetic.SyntheticSource("test_cross_area", count, settings=synthetic.SyntheticSettings(
      image_hw=image_hw, num_frames=views))
  rng = np.random.default_rng(0)
  out = []
  for i in range(count):
    gt, mask = world_points(source[i])
    rows = {}
    for name, (scale, with_scale) in {**ROWS, **ABLATION_ROWS}.items():
      q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
      q *= np.sign(np.linalg.det(q))
      noise = 0.02 * np.abs(gt).mean() * rng.normal(size=gt.shape)
      rows[name] = (scale * (gt + noise) @ q.T + rng.normal(size=3), with_scale)
    out.append((rows, gt, mask))
  return out


def protocol(batch, names):
  """The batch with only the rows `names` of each scene: what one protocol scores."""
  return [({name: rows[name] for name in names}, gt, mask) for rows, gt, mask in batch]


def per_row(batch):
  return [{row: metrics.reconstruction_metrics(p, gt, mask, with_scale=s)
           for row, (p, s) in rows.items()} for rows, gt, mask in protocol(batch, ROWS)]


def rows_together(batch):
  return [metrics.scene_reconstruction_metrics(rows, gt, mask)
          for rows, gt, mask in protocol(batch, ROWS)]


def in_threads(batch):
  return metrics.batch_reconstruction_metrics(protocol(batch, ROWS))


def both(batch, memos=None):
  """The pointcloud protocol's rows, then the ablation's, each call in threads."""
  return [metrics.batch_reconstruction_metrics(protocol(batch, names), memos=memos)
          for names in (ROWS, (*ABLATION_ROWS, "Ours"))]


WAYS = {"per row, scene by scene": per_row, "rows together, scene by scene": rows_together,
        "rows together, scenes in threads": in_threads}
BOTH = {"apart": both, "sharing a memo": lambda batch: both(batch, [{} for _ in batch])}


def table(batch, ways: dict, repeats: int, header: str) -> None:
  """Each way `repeats` times, alternated; its median, the ratio to the first and whether its
  numbers are the first's."""
  times, results = {w: [] for w in ways}, {}
  for _ in range(repeats):
    for way, fn in ways.items():
      start = time.perf_counter()
      results[way] = fn(batch)
      times[way].append(time.perf_counter() - start)
  anchor = statistics.median(times[next(iter(ways))])
  first = results[next(iter(ways))]
  print(f"| {header} | s / batch | ratio | numbers as the first row's |\n|---|---|---|---|")
  for way in ways:
    t = statistics.median(times[way])
    print(f"| {way} | {t:.2f} | {t / anchor:.2f} | {'yes' if results[way] == first else 'NO'} |")


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--scenes", type=timing.count, default=8, help="scenes in the batch")
  parser.add_argument("--views", type=timing.count, default=2, help="views per scene")
  parser.add_argument("--image", default="112,224", help="H,W of each view")
  parser.add_argument("--repeats", type=timing.count, default=3,
                      help="alternations of the three ways")
  args = parser.parse_args(argv)
  image_hw = tuple(int(x) for x in args.image.split(","))
  batch = scenes(args.scenes, image_hw, args.views)
  points = int(np.mean([mask.sum() for _, _, mask in batch]))
  print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; {args.scenes} "
        f"scenes of {args.views} x {image_hw[0]}x{image_hw[1]} ({points} GT points each), "
        f"{len(ROWS)} rows; median of {args.repeats}")
  table(batch, WAYS, args.repeats, "way")
  print()
  table(batch, BOTH, args.repeats, "pointcloud and ablation")


if __name__ == "__main__":
  main()
