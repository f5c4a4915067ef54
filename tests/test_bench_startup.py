"""bench/startup.py: both variants measure the smoke config's setup, trace and lowering."""

import pytest

from bench import startup
from satjax.models import attention


def test_both_variants_measure_and_a_bad_one_is_refused(monkeypatch):
  monkeypatch.setattr(attention, "_attention", attention._attention)  # "plain" replaces it
  for variant in ("jitted", "plain"):
    row = startup.measure("configs/synthetic.py:smoke", variant)
    assert set(row) == {"make_setup_s", "trace_s", "lower_s"} and min(row.values()) > 0, row
  assert not hasattr(attention._attention, "lower")  # the plain function ran the second time
  with pytest.raises(ValueError, match="variant must be one of"):
    startup.measure("configs/synthetic.py:smoke", "fast")
