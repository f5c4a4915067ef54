"""bench/pi3_load.py: it writes upstream-format checkpoints once, and every side loads them and runs.

The torch side runs only where SATJAX_TORCH_PYTHON (a python with torch, numpy, huggingface_hub,
safetensors) and SATJAX_UPSTREAM_PI3 (an upstream yyfz/Pi3 checkout) are set.
"""

import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "pi3_load.py"
TORCH_PYTHON = os.environ.get("SATJAX_TORCH_PYTHON")
UPSTREAM = os.environ.get("SATJAX_UPSTREAM_PI3")


def bench(*args: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                        cwd=REPO, timeout=600)


def test_usage_errors():
  out = bench("--torch_python=/nowhere/python", "--row=tiny")
  assert out.returncode and "--upstream_dir" in out.stderr
  out = bench("--row=huge")
  assert out.returncode and "unknown row 'huge'" in out.stderr


def test_tiny_satjax_sides(tmp_path):
  out = bench("--row=tiny", "--alternations=1", "--threads=1", f"--workdir={tmp_path}")
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  folder = tmp_path / "tiny"
  assert f"wrote {folder / 'model.safetensors'}" in out.stdout
  assert f"wrote {folder / 'converted'}" in out.stdout
  for side in ("safetensors", "orbax"):
    line = next(l for l in out.stdout.splitlines() if l.startswith(f"| {side} | 1 |"))
    load_s, load_rss, forward_s, peak = (float(c) for c in line.strip("|").split("|")[2:6])
    assert load_s > 0 and forward_s > 0 and 0 < load_rss <= peak
    assert f"| {side} | 575996 |" in out.stdout  # the summary: every weight of Pi3Config.tiny
  assert "| torch |" not in out.stdout


@pytest.mark.skipif(not (TORCH_PYTHON and UPSTREAM),
                    reason="set SATJAX_TORCH_PYTHON and SATJAX_UPSTREAM_PI3 for the torch side")
def test_tiny_all_sides(tmp_path):
  out = bench(f"--torch_python={TORCH_PYTHON}", f"--upstream_dir={UPSTREAM}", "--row=tiny",
              "--alternations=1", f"--workdir={tmp_path}")
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  for side in ("torch", "safetensors", "orbax"):  # upstream loads satjax's file with strict=True
    assert f"| {side} | 575996 |" in out.stdout
