"""bench/pi3_vs_torch.py: its flags, the tiny sizes it hands upstream, and a tiny run.

The torch half runs only where SATJAX_TORCH_PYTHON (a python with torch, numpy, huggingface_hub)
and SATJAX_UPSTREAM_PI3 (an upstream yyfz/Pi3 checkout) are set; torch is no dependency of satjax.
"""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from bench.pi3_model import upstream_dims

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "pi3_vs_torch.py"
TORCH_PYTHON = os.environ.get("SATJAX_TORCH_PYTHON")
UPSTREAM = os.environ.get("SATJAX_UPSTREAM_PI3")


def bench(*args: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                        cwd=REPO, timeout=600)


def test_help_and_usage_errors():
  assert "--torch_python" in bench("--help").stdout
  out = bench("--torch_python=/nowhere/python", "--rows=tiny")
  assert out.returncode and "--upstream_dir" in out.stderr
  out = bench("--rows=tiny,huge")
  assert out.returncode and "unknown rows ['huge']" in out.stderr


def test_tiny_dims_are_the_parity_fixtures():
  """The sizes the torch side builds upstream Pi3 at are those the parity fixture was built at."""
  want = json.loads((REPO / "tests" / "fixtures" / "pi3" / "config.json").read_text())["dims"]
  got = upstream_dims("tiny")
  enc, dec = want["encoder"], want["decoder"]
  assert got["encoder"] == dict(width=enc["embed_dim"], depth=enc["depth"],
                                num_heads=enc["num_heads"],
                                mlp_ratio=enc["mlp_hidden"] // enc["embed_dim"],
                                pos_grid=enc["pos_embed_grid"][0],
                                num_registers=enc["num_register_tokens"], patch_size=14)
  assert (got["dec_width"], got["dec_depth"], got["dec_heads"], got["dec_mlp_ratio"]) == (
      dec["dim"], dec["depth"], dec["num_heads"], dec["mlp_hidden"] // dec["dim"])
  for name in ("point_decoder", "camera_decoder"):
    w = want[name]
    assert got["heads"][name] == dict(width=w["dec_embed_dim"], depth=w["depth"],
                                      num_heads=w["dec_num_heads"], mlp_ratio=w["mlp_ratio"],
                                      out_dim=w["out_dim"])
  assert got["heads"]["conf_decoder"] == got["heads"]["point_decoder"]
  assert upstream_dims("large") is None  # upstream's Pi3() as it is


def test_tiny_row_satjax_side():
  out = bench("--rows=tiny", "--alternations=1", "--runs=1", "--threads=1")
  assert out.returncode == 0, out.stderr[-2000:]
  line = next(l for l in out.stdout.splitlines() if l.startswith("| tiny | 1 |"))
  cells = [c.strip() for c in line.strip("|").split("|")]
  assert cells[2] == "-" and float(cells[3]) > 0  # no torch; a satjax time
  assert cells[-1] == "- / -"  # no device memory count on the CPU
  assert "satjax on cpu (jax's default matmul precision default)" in out.stdout
  assert "| tiny | - / 575996 |" in out.stdout  # the summary, with satjax's parameter count


@pytest.mark.skipif(not (TORCH_PYTHON and UPSTREAM),
                    reason="set SATJAX_TORCH_PYTHON and SATJAX_UPSTREAM_PI3 for the torch side")
def test_tiny_row_both_sides():
  out = bench(f"--torch_python={TORCH_PYTHON}", f"--upstream_dir={UPSTREAM}", "--rows=tiny",
              "--alternations=1", "--runs=1")
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  assert "| tiny | 575996 / 575996 |" in out.stdout  # the same model on both sides
  assert out.stdout.count("**") == 2  # the ratio of medians
