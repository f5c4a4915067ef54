"""bench/pi3_memory.py: its usage errors, and a tiny run of satjax's orders.

The torch side runs only where SATJAX_TORCH_PYTHON (a python with torch, numpy, huggingface_hub)
and SATJAX_UPSTREAM_PI3 (an upstream yyfz/Pi3 checkout) are set; torch is no dependency of satjax.
"""

import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "pi3_memory.py"
TORCH_PYTHON = os.environ.get("SATJAX_TORCH_PYTHON")
UPSTREAM = os.environ.get("SATJAX_UPSTREAM_PI3")
pytestmark = pytest.mark.skipif(not os.path.exists("/proc/self/status"),
                                reason="the bench reads Linux's /proc/self/status")


def bench(*args: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                        cwd=REPO, timeout=600)


def test_usage_errors():
  out = bench("--torch_python=/nowhere/python")
  assert out.returncode and "--upstream_dir" in out.stderr
  out = bench("--rows=tiny,huge", "--orders=build_first,sideways")
  assert out.returncode and "unknown rows or orders ['huge', 'sideways']" in out.stderr


def steps(stdout: str, side: str) -> dict[str, list[float]]:
  rows = [l.strip("|").split("|") for l in stdout.splitlines() if l.startswith(f"| tiny | {side} |")]
  return {c[2].strip(): [float(x) for x in c[3:]] for c in rows if len(c) == 7}


def test_tiny_orders():
  args = ["--rows=tiny", "--threads=1", "--orders=compile_first+trim"]  # one process: ~8 s
  if TORCH_PYTHON and UPSTREAM:
    args += [f"--torch_python={TORCH_PYTHON}", f"--upstream_dir={UPSTREAM}"]
  out = bench(*args)
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  trimmed = steps(out.stdout, "compile_first+trim")
  # The order's steps in the order it takes them.
  assert list(trimmed) == ["client", "compiled", "malloc_trim(0)", "weights built", "two forwards"]
  for rss, anon, file, high_water in trimmed.values():
    assert rss == pytest.approx(anon + file, abs=0.011) and high_water >= rss
  # The high-water mark only rises, and the compile raises it (XLA's compiler heap).
  marks = [row[3] for row in trimmed.values()]
  assert marks == sorted(marks) and trimmed["compiled"][3] > trimmed["client"][3]
  # glibc hands back heap the compiler freed: the resident set falls, its high-water mark stays.
  assert trimmed["malloc_trim(0)"][0] < trimmed["compiled"][0]
  assert trimmed["malloc_trim(0)"][3] == trimmed["compiled"][3]
  summary = [l for l in out.stdout.splitlines() if l.startswith("| tiny | ") and l.count("|") == 6]
  assert [l.split("|")[2].strip() for l in summary] == (
      ["torch"] * bool(TORCH_PYTHON and UPSTREAM) + ["compile_first+trim"])
