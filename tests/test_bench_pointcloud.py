"""bench/pointcloud.py: every way of scoring a batch of clouds gives the same numbers."""

from bench import pointcloud


def test_a_tiny_batch_prints_every_way_with_the_same_numbers(capsys):
  pointcloud.main(["--scenes=2", "--repeats=1", "--image=28,56"])
  out = capsys.readouterr().out
  rows = [line for line in out.splitlines() if line.startswith("| ") and " s / batch " not in line]
  assert [r.split(" | ")[0][2:] for r in rows] == [*pointcloud.WAYS, *pointcloud.BOTH]
  assert all(r.endswith("| yes |") for r in rows), out
