"""bench/localization_ceiling.py runs as documented and its rows mean what they say."""

import math
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_a_tiny_run_prints_every_row():
  out = subprocess.run([sys.executable, str(REPO / "bench" / "localization_ceiling.py"),
                        "--samples=2", "--z_max=12", "--yaw_steps=3"],
                       capture_output=True, text=True, cwd="/", timeout=600)
  assert out.returncode == 0, out.stderr
  rows = [line.split("|")[1:-1] for line in out.stdout.splitlines()
          if line.startswith("| labels") or line.startswith("| colours")]
  assert [(r[0].strip(), r[2].strip()) for r in rows] == [
      (k, h) for k in ("labels", "colours") for h in ("true", "prior", "search")]
  for r in rows:
    values = [float(v) for v in r[3:]]
    assert all(math.isfinite(v) and v >= 0 for v in values), r
    if r[2].strip() == "true":
      assert values[-1] == 0.0  # the true heading has no yaw error
    else:  # the prior's heading noise is up to 10 degrees, and the search stays within it
      assert values[-1] <= 20.0
