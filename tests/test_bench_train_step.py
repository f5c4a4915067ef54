"""bench/train_step.py: a row or step count it cannot run is refused by name, before any process."""

import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def bench(*args: str) -> subprocess.CompletedProcess:  # a process of its own: the script's flags
  return subprocess.run([sys.executable, str(REPO / "bench" / "train_step.py"), *args],
                        capture_output=True, text=True, cwd=REPO, timeout=120)


def test_an_unknown_row_or_no_step_is_a_usage_error():
  out = bench("--rows=synthtic")  # was skipped: nothing ran, and it exited 0
  assert out.returncode and "unknown rows ['synthtic']" in out.stderr, out
  out = bench("--rows=synthetic", "--steps=0")
  assert out.returncode and "--steps=0" in out.stderr, out
