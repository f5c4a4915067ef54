"""bench/data.py: the real-loader rows time their fixture sources, whatever their length (the
nuScenes row names the repo fixture's version and cameras, so another folder may not fit it)."""

import math

from bench import data
from satjax.data import synthetic


def test_the_kitti_and_oxford_rows_are_timed_on_their_fixtures():
  rows = dict(data.real_loader_rows(samples=2))
  for name in ("kitti test1 (fixture, 1 view, sat 512)", "oxford test1 (fixture, sat 512)"):
    assert "error" not in rows[name], (name, rows[name])
    assert math.isfinite(rows[name]["median_ms"]) and rows[name]["per_s"] > 0, (name, rows[name])


def test_a_pipeline_rows_cpu_counts_its_worker_processes():
  """The workers render the samples: the main process's CPU alone (what the row reported) was a
  tenth of a sample's (2.6 against 57 ms on a 2-core VM)."""
  source = data.time_source(synthetic.SyntheticSource("train", 100), samples=2, warmup=1)
  row = data.pipeline_rate(workers=2, samples=8, batch_size=4)
  assert row["cpu_ms"] > 0.5 * source["cpu_ms"], (row, source)
