"""bench/beta_hat.py: the bisection and the sort it replaced give the same scales."""

from bench import beta_hat


def test_the_variants_agree_and_are_timed():
  r = beta_hat.measure(batch=3, points=500, rounds=1, calls=1)
  assert r["agree"] == r["batch"] == 3
  assert r["sort"] > 0 and r["bisection"] > 0
