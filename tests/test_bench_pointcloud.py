"""bench/pointcloud.py: the three ways of scoring a batch of clouds give the same numbers."""

from bench import pointcloud


def test_a_tiny_batch_prints_every_way_with_the_same_numbers(capsys):
  pointcloud.main(["--scenes=2", "--repeats=1", "--image=28,56"])
  out = capsys.readouterr().out
  rows = [line for line in out.splitlines() if line.startswith("| ") and "way" not in line]
  assert [r.split(" | ")[0][2:] for r in rows] == list(pointcloud.WAYS)
  assert all(r.endswith("| yes |") for r in rows), out
