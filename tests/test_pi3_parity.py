"""Pi3 and its DINOv2 encoder vs the upstream PyTorch code, on the fixture folder.

Every case, shape and expected value comes from the folder's own files, so any folder of the
same format (other dims, sizes, N) runs through the same tests. Tolerance: the issue's bar of
1e-4 absolute in float32; the upstream code run in float64 already differs from its own float32
outputs by up to ~2e-5, and this port lands at the same order.
"""

import numpy as np
import pytest

import jax

from satjax.models import convert
from satjax.models.pi3 import Pi3, flat_intermediates
from satjax.models.vit import DinoV2

ATOL = 1e-4
# The DINOv2 fixture names one intermediate differently from the Pi3 fixtures.
DINO_ALIASES = {"pos_embed_interp": "enc_pos_embed"}
DINO_OUTPUTS = ("x_norm_clstoken", "x_norm_regtokens", "x_norm_patchtokens", "x_prenorm",
                "pos_embed_interp")


@pytest.fixture(scope="module")
def fixture_model(pi3_fixtures):
  config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  return convert.load_pi3(pi3_fixtures / "model.safetensors", config)


def compare(expected: dict[str, np.ndarray], actual: dict[str, jax.Array]) -> list[str]:
  """Every expected array must exist in `actual` with the same shape, within ATOL."""
  problems = []
  for name, want in expected.items():
    if name not in actual:
      problems.append(f"{name}: not produced")
      continue
    got = np.asarray(actual[name])
    if got.shape != want.shape:
      problems.append(f"{name}: shape {got.shape}, upstream {want.shape}")
    elif (err := float(np.abs(got.astype(np.float64) - want).max())) > ATOL:
      problems.append(f"{name}: max abs error {err:.3g} > {ATOL}")
  return problems


def test_pi3_vs_reference(fixture_model, pi3_fixtures, pi3_case):
  config, params = fixture_model
  data = dict(np.load(pi3_fixtures / pi3_case))
  images = data.pop("imgs").transpose(0, 1, 3, 4, 2)  # (B, N, 3, H, W) -> (B, N, H, W, 3)
  apply = jax.jit(lambda p, x, mask=None: Pi3(config).apply({"params": p}, x, mask,
                                                           mutable="intermediates"))
  outputs, state = apply(params, images)
  actual = {**flat_intermediates(state), **outputs}
  problems = compare(data, actual)
  assert not problems, f"{pi3_case}:\n" + "\n".join(problems)
  # The padded-view mask of a batch with no padding changes no output or intermediate. Not to the
  # bit: the masked program is another program, and the suite's XLA flags (tests/conftest.py) fuse
  # the two differently, float32 ulps apart (5e-7 of the largest value on io_b's points, the
  # most there); a mask that leaks moves them by far more than the 1e-5 allowed.
  outputs, state = apply(params, images, np.ones(images.shape[:2], bool))
  masked = {**flat_intermediates(state), **outputs}
  assert set(masked) == set(actual)
  moved = lambda a, b: np.abs(np.asarray(a, np.float64) - b).max() / max(np.abs(b).max(), 1e-30)
  changed = [name for name in actual if moved(masked[name], actual[name]) > 1e-5]
  assert not changed, f"{pi3_case}: an all-True view_mask changes {changed}"


def test_dinov2_vs_reference(fixture_model, pi3_fixtures):
  config, params = fixture_model
  data = dict(np.load(pi3_fixtures / "dinov2_tiny_io.npz"))
  # Group arrays by suffix: input "x<suffix>" and outputs "<name><suffix>".
  groups: dict[str, dict[str, np.ndarray]] = {}
  for key, value in data.items():
    base = next((b for b in DINO_OUTPUTS if key == b or key.startswith(b + "_")), None)
    if base is not None:
      groups.setdefault(key[len(base):], {})[base] = value
  assert groups, "no DINOv2 outputs in the fixture"
  encoder = DinoV2(config.encoder)
  for suffix, expected in groups.items():
    x = data["x" + suffix].transpose(0, 2, 3, 1)  # (B, 3, H, W) -> (B, H, W, 3)
    outputs, state = encoder.apply({"params": params["encoder"]}, x, mutable="intermediates")
    actual = {**outputs, **{k: v for k, v in flat_intermediates(state).items()}}
    actual.update({alias: actual[name] for alias, name in DINO_ALIASES.items()})
    problems = compare(expected, actual)
    assert not problems, f"input x{suffix}:\n" + "\n".join(problems)
