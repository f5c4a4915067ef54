"""bench/gemm.py: the variants compute the same product, each to its precision."""

import pathlib
import subprocess
import sys

import pytest

from bench import gemm


def test_variants_are_the_product_to_their_precision():
  r = gemm.measure((24, 512, 16), rounds=1, calls=1)
  assert set(r) == set(gemm.variants())
  assert r["float32"]["error"] < 1e-6
  # One bf16 rounding of each operand: ~2^-9 relative; three passes recover ~16 bits of it.
  assert 1e-4 < r["bf16->f32"]["error"] < 2e-2 and r["bf16->bf16"]["error"] < 2e-2
  assert r["bf16x3"]["error"] < r["bf16->f32"]["error"] / 30
  assert r["bf16x3+split"]["error"] == r["bf16x3"]["error"]
  assert all(v["ms"] > 0 and v["gflops"] > 0 for v in r.values())


def test_a_bad_shape_is_named():
  assert gemm.parse_shape("261x1024x4096") == (261, 1024, 4096)
  with pytest.raises(ValueError, match="'261x1024' is not MxKxN"):
    gemm.parse_shape("261x1024")
  with pytest.raises(ValueError, match="'0x1024x4096' has a size below 1"):
    gemm.parse_shape("0x1024x4096")


def test_no_round_or_call_is_a_usage_error():
  """--rounds=0 printed a table of nan (the median of no rounds) and exited 0."""
  script = pathlib.Path(__file__).resolve().parents[1] / "bench" / "gemm.py"
  for flag in ("--rounds=0", "--calls=0"):
    out = subprocess.run([sys.executable, str(script), "--shapes=8x8x8", flag],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode and f"flag {flag}" in out.stderr, (flag, out.stdout, out.stderr)
