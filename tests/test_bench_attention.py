"""bench/attention.py: every backend it times computes the model's attention, masks included."""

import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:  # a process of its own: the script's flags
  return subprocess.run([sys.executable, str(REPO / "bench" / "attention.py"), *args],
                        capture_output=True, text=True, cwd=REPO, timeout=300)


def test_the_backends_agree_and_a_missing_one_says_why():
  out = run("--rows=tiny", "--dtype=float32", "--rounds=1", "--calls=1")
  assert out.returncode == 0, out.stderr[-2000:]
  rows = {cells[2]: cells[3:] for line in out.stdout.splitlines() if line.startswith("| tiny ")
          for cells in [[c.strip() for c in line.strip("|").split("|")]]}
  assert set(rows) == {"satjax", "jax_xla", "jax_cudnn"}, out.stdout
  for name in ("satjax", "jax_xla"):
    fwd_ms, fwd_bwd_ms, diff = rows[name]
    assert float(fwd_ms) > 0 and float(fwd_bwd_ms) > 0
    assert float(diff) < 1e-5, (name, diff)  # the masked keys weigh nothing in either
  assert "Error" in rows["jax_cudnn"][0] or float(rows["jax_cudnn"][2]) < 1e-2, rows["jax_cudnn"]


def test_an_unknown_row_is_named():
  out = run("--rows=tiny,huge")
  assert out.returncode and "unknown rows ['huge']" in out.stderr


def test_no_round_or_call_is_a_usage_error():  # --rounds=0 printed nan times and exited 0
  for flag in ("--rounds=0", "--calls=0"):
    out = run("--rows=tiny", "--dtype=float32", flag)
    assert out.returncode and f"flag {flag}" in out.stderr, (flag, out.stdout, out.stderr)
