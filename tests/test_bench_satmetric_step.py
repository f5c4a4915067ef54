"""bench/satmetric_step.py: a row, mode or dtype it does not have is refused by name up front."""

import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def bench(*args: str) -> subprocess.CompletedProcess:  # a process of its own: the script's flags
  return subprocess.run([sys.executable, str(REPO / "bench" / "satmetric_step.py"), *args],
                        capture_output=True, text=True, cwd=REPO, timeout=120)


def test_unknown_rows_modes_and_dtypes_are_usage_errors():
  # "bwd" was timed as fwd_bwd and printed as "bwd"; "huge" failed in a process of its own.
  out = bench("--rows=huge", "--modes=fwd,bwd", "--dtypes=float32,float16")
  assert out.returncode and "unknown rows, modes or dtypes ['huge', 'bwd', 'float16']" in out.stderr
  assert "failed" not in out.stdout  # refused before any cell's process
  out = bench("--rows=tiny_n1", "--runs=0")
  assert out.returncode and "--runs=0" in out.stderr, out
