"""bench/timing.py: what the benchmark scripts share (standard library only)."""

import os
import pathlib
import re
import subprocess
import sys

import jax

from bench.timing import gib, git_commit, peak_device_gib, utilisation


def test_utilisation_is_of_the_cards_own_dense_bf16_peak():
  """The most specific name a device kind contains decides its peak (an H100 PCIe is not an SXM
  H100, an L40S not an L40); remat rows count recomputed FLOPs, so they are HFU, not MFU."""
  assert utilisation("NVIDIA H100 80GB HBM3", "bfloat16", False, 0.45 * 989.4e3) == "MFU 45%"
  assert utilisation("NVIDIA H100 PCIe", "bfloat16", False, 0.45 * 989.4e3) == "MFU 59%"
  assert utilisation("NVIDIA H200", "bfloat16", True, 0.30 * 989.4e3) == "HFU 30%"
  assert utilisation("NVIDIA L40S", "bfloat16", False, 181.0e3) == "MFU 50%"
  assert utilisation("NVIDIA L40", "bfloat16", False, 181.0e3) == "MFU 100%"
  assert utilisation("NVIDIA H100 80GB HBM3", "float32", False, 1e5) == "–"
  assert utilisation("cpu", "bfloat16", False, 1e3) == "–"


def test_the_upstream_commit_is_its_own_checkouts_or_none(tmp_path):
  """A copy of upstream without .git (a `git archive`) inside another repository is not reported
  as that repository's commit."""
  git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True,
                                  capture_output=True, text=True).stdout.strip()
  git("init", "-q")
  git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "x")
  (tmp_path / "Pi3").mkdir()
  assert git_commit(str(tmp_path)) == git("rev-parse", "--short", "HEAD")
  assert git_commit(str(tmp_path / "Pi3")).startswith("? ")
  assert git_commit(str(tmp_path / "nowhere")).startswith("? ")


def test_device_peak_is_the_accelerators_count_and_none_on_the_cpu(monkeypatch):
  class Card:
    def __init__(self, stats):
      self.stats = stats

    def memory_stats(self):
      return self.stats

  for stats, want in (({"peak_bytes_in_use": 3 * 2 ** 30, "bytes_in_use": 1}, "3.00"),
                      (None, "-"), ({"bytes_in_use": 1}, "-")):
    monkeypatch.setattr(jax, "devices", lambda stats=stats: [Card(stats)])
    assert gib(peak_device_gib()) == want


def test_a_bench_whose_row_failed_exits_1_after_its_table():
  """A row's process that dies (here: XLA refuses a flag the rows inherit) is a table row saying
  so, and the bench's exit status says it too, as a script or CI running it reads it. Run side by
  side."""
  bench = pathlib.Path(__file__).resolve().parents[1] / "bench"
  cases = [["pi3_forward.py", "--rows=tiny_n1", "--dtypes=float32"],
           ["satmetric_step.py", "--rows=tiny_n1", "--modes=fwd", "--dtypes=float32"],
           ["train_step.py", "--rows=synthetic", "--steps=1"]]
  env = {**os.environ, "XLA_FLAGS": "--xla_no_such_flag"}
  running = [subprocess.Popen([sys.executable, str(bench / args[0]), *args[1:]], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for args in cases]
  for args, proc in zip(cases, running):
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, (args, out, err[-500:])
    assert "| failed: " in out and "--xla_no_such_flag" in out, (args, out)


def test_a_count_flag_below_1_is_refused_by_name_before_any_work():
  """0 runs, rounds or samples printed tables of NaN or died in an empty median; every bench's
  count flags are bounded (absl's lower_bound, argparse's timing.count). Run side by side."""
  bench = pathlib.Path(__file__).resolve().parents[1] / "bench"
  cases = {"data.py": "--samples=0", "pointcloud.py": "--repeats=0", "bev.py": "--runs=0",
           "beta_hat.py": "--rounds=0", "pi3_profile.py": "--forwards=0",
           "pi3_vs_torch.py": "--alternations=0"}
  running = {script: subprocess.Popen([sys.executable, str(bench / script), flag],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for script, flag in cases.items()}
  for script, proc in running.items():
    _, err = proc.communicate(timeout=300)
    name = cases[script].split("=")[0]
    assert proc.returncode and re.search(rf"{name}(=0)?: (must be >= 1|0 is not a positive)",
                                         err), (script, err[-500:])
