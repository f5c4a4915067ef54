"""Pi3 behaviour beyond parity: view-permutation equivariance, bad shapes, bfloat16, remat."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax.models import convert
from satjax.models.pi3 import Pi3, Pi3Config, check_image_shape


@pytest.fixture(scope="module")
def fixture_model(pi3_fixtures):
  # Trained-like upstream weights mix views strongly; a fresh init (LayerScale 0.01) barely does.
  config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  return convert.load_pi3(pi3_fixtures / "model.safetensors", config)


def forward(config, params, images):
  return jax.jit(lambda p, x: Pi3(config).apply({"params": p}, x))(params, images)


def test_views_permute_outputs(fixture_model):
  config, params = fixture_model
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(0), (2, 3, 2 * p, 3 * p, 3))
  perm = np.array([2, 0, 1])
  changed = images.at[:, 2].set(1 - images[:, 2])
  out = forward(config, params, jnp.concatenate([images, images[:, perm], changed]))  # one compile
  base, permuted, other = (jax.tree.map(lambda x: x[i:i + 2], out) for i in (0, 2, 4))
  for name in ("points", "local_points", "conf", "camera_poses", "decoder_features"):
    np.testing.assert_allclose(permuted[name], base[name][:, perm], atol=1e-4, err_msg=name)
  # Equivariance would hold trivially if views never interacted: changing view 2 moves view 0.
  assert np.abs(other["points"][:, 0] - base["points"][:, 0]).max() > 1e-2


@pytest.mark.parametrize("shape, nearest", [((1, 2, 50, 84, 3), "56x84"),
                                            ((1, 1, 224, 230, 3), "224x224"),
                                            ((2, 1, 5, 14, 3), "14x14")])
def test_bad_image_size_names_shape_and_nearest_valid(shape, nearest):
  with pytest.raises(ValueError, match=rf"{shape[2]}, {shape[3]}.*nearest valid size is {nearest}"):
    check_image_shape(shape)


def test_bad_image_layout_is_rejected():
  with pytest.raises(ValueError, match=r"\(B, N, H, W, 3\)"):
    check_image_shape((1, 3, 56, 84))  # no view axis
  with pytest.raises(ValueError, match=r"\(B, N, H, W, 3\)"):
    check_image_shape((1, 1, 3, 56, 84))  # channels first


def test_bfloat16_compute_keeps_float32_params_and_heads(fixture_model):
  config, params = fixture_model
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(1), (1, 2, 2 * p, 2 * p, 3))
  f32 = forward(config, params, images)
  bf16_config = dataclasses.replace(config, compute_dtype="bfloat16")
  jaxpr = str(jax.make_jaxpr(lambda p, x: Pi3(bf16_config).apply({"params": p}, x))(params, images))
  assert "bf16" in jaxpr
  bf16 = forward(bf16_config, params, images)
  for name in ("points", "local_points", "conf", "camera_poses"):
    assert bf16[name].dtype == jnp.float32, name  # upstream runs the heads in float32
    assert np.isfinite(bf16[name]).all(), name
  # bfloat16 has ~3 significant digits; the outputs must still agree to a few percent.
  rel = np.abs(bf16["points"] - f32["points"]).mean() / np.abs(f32["points"]).mean()
  assert rel < 0.05, rel
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))


def test_remat_changes_nothing_but_memory():
  config = Pi3Config.tiny(dec_depth=2, head_depth=1)  # every block kind, half the compile time
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(2), (1, 2, p, 2 * p, 3))
  params = Pi3(config).init(jax.random.key(3), images)["params"]

  def loss(params, config):
    return Pi3(config).apply({"params": params}, images)["points"].sum()

  remat_config = dataclasses.replace(config, remat=True)
  jaxpr = str(jax.make_jaxpr(loss, static_argnums=1)(params, remat_config))
  blocks = config.encoder.depth + config.dec_depth + 3 * config.head_depth
  assert len(re.findall(r"\b(?:remat\w*|checkpoint)\[", jaxpr)) == blocks
  plain = jax.jit(jax.value_and_grad(loss), static_argnums=1)(params, config)
  remat = jax.jit(jax.value_and_grad(loss), static_argnums=1)(params, remat_config)
  # Same maths, recomputed: equal up to float32 reassociation.
  np.testing.assert_allclose(remat[0], plain[0], rtol=1e-5)
  for a, b in zip(jax.tree.leaves(remat[1]), jax.tree.leaves(plain[1])):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * np.abs(b).max())
