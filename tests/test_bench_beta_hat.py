"""bench/beta_hat.py as a user runs it: the bisection and the sort it replaced give the same scales."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_variants_agree_and_are_timed():
  # A subprocess: its absl flags (--rounds, --batch...) would clash with other benches' here.
  out = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "beta_hat.py"), "--batch=3",
                        "--points=500", "--rounds=1", "--calls=1"], capture_output=True, text=True,
                       check=True).stdout
  row = re.search(r"\| beta_hat, 3 x 500 points \| ([\d.]+) \| ([\d.]+) \| [\d.]+ \| (\d+) / 3 \|",
                  out)
  assert row, out
  assert float(row[1]) > 0 and float(row[2]) > 0 and row[3] == "3"
