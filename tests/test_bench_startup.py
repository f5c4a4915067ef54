"""bench/startup.py: every variant measures the smoke config's setup, trace and lowering."""

import pytest

from bench import startup
from satjax.models import attention, blocks


def test_every_variant_measures_and_a_bad_one_is_refused(monkeypatch):
  monkeypatch.setattr(attention, "_attention", attention._attention)  # "plain" replaces it
  monkeypatch.setattr(blocks, "_JittedBlock", blocks._JittedBlock)  # and "plain_blocks" this
  for variant in ("jitted", "plain_blocks", "plain"):
    row = startup.measure("configs/synthetic.py:smoke", variant)
    assert set(row) == {"make_setup_s", "trace_s", "lower_s"} and min(row.values()) > 0, row
  # The plain block class and attention's Python function ran the last time.
  assert blocks.stacked_block() is blocks.Block and not hasattr(attention._attention, "lower")
  with pytest.raises(ValueError, match="variant must be one of"):
    startup.measure("configs/synthetic.py:smoke", "fast")
