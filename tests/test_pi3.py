"""Pi3 behaviour beyond parity: view-permutation equivariance, padded views, bad shapes, bfloat16,
remat, and the masked attention it rests on."""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax.models import attention, convert, precision
from satjax.models import pi3 as pi3_lib
from satjax.models.attention import dot_product_attention
from satjax.models.pi3 import (HEAD_DECODERS, Pi3, Pi3Config, check_image_shape,
                               flat_intermediates)


@pytest.fixture(scope="module")
def fixture_model(pi3_fixtures):
  # Trained-like upstream weights mix views strongly; a fresh init (LayerScale 0.01) barely does.
  config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  return convert.load_pi3(pi3_fixtures / "model.safetensors", config)


@functools.partial(jax.jit, static_argnums=0)
def forward(config, params, images, view_mask=None):
  return Pi3(config).apply({"params": params}, images, view_mask)


OUTPUTS = ("points", "local_points", "conf", "camera_poses", "decoder_features")


def test_views_permute_outputs_and_padded_views_change_nothing(fixture_model):
  config, params = fixture_model
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(0), (2, 3, 2 * p, 3 * p, 3))
  perm = np.array([2, 0, 1])
  changed = images.at[:, 2].set(1 - images[:, 2])
  garbage = images.at[:, 2].set(jax.random.normal(jax.random.key(1), images[:, 2].shape) * 5)
  mask = np.ones((8, 3), bool)
  mask[6:, 2] = False  # the last view of the garbage rows is padding
  out = forward(config, params, jnp.concatenate([images, images[:, perm], changed, garbage]), mask)
  base, permuted, other, padded = (jax.tree.map(lambda x: x[i:i + 2], out) for i in (0, 2, 4, 6))
  for name in OUTPUTS:
    np.testing.assert_allclose(permuted[name], base[name][:, perm], atol=1e-4, err_msg=name)
  # Equivariance would hold trivially if views never interacted: changing view 2 moves view 0.
  assert np.abs(other["points"][:, 0] - base["points"][:, 0]).max() > 1e-2

  # A padded view is as good as no view: the real views get what they get without it.
  two_views = forward(config, params, images[:, :2], np.ones((2, 2), bool))
  for name in OUTPUTS:
    # 1e-5, but `points` (the pose applied to x exp(z), y exp(z), exp(z)) amplifies the float32
    # rounding of the attention sums, which sum in another order with a third (masked) key set.
    tol = 1e-4 if name == "points" else 1e-5
    np.testing.assert_allclose(padded[name][:, :2], two_views[name], rtol=tol, atol=1e-5,
                               err_msg=name)
  assert np.abs(two_views["points"] - base["points"][:, :2]).max() > 1e-2  # view 2 did matter


def test_view_mask_must_be_batch_by_views_bool(fixture_model):
  config, params = fixture_model
  images = jnp.zeros((2, 3, 14, 14, 3))
  for bad in (np.ones((2, 2), bool), np.ones((2, 3), np.float32)):
    with pytest.raises(ValueError, match=rf"view_mask must be \(2, 3\) bool .*{bad.dtype}"):
      Pi3(config).apply({"params": params}, images, bad)


def test_the_trunk_alone_is_the_full_models_trunk_without_the_heads_params(fixture_model):
  config, params = fixture_model
  images = jax.random.uniform(jax.random.key(3), (1, 2, 28, 42, 3))
  trunk = pi3_lib.trunk_params(params)
  assert set(params) - set(trunk) == set(pi3_lib.HEADS)
  out = jax.jit(Pi3(config, trunk_only=True).apply)({"params": trunk}, images)
  assert set(out) == {"decoder_features"}
  np.testing.assert_allclose(out["decoder_features"],  # to XLA's rounding of another program
                             forward(config, params, images)["decoder_features"], atol=2e-6)


def test_a_compute_dtype_it_cannot_run_is_refused_by_name():
  for bad in ("bf16", "int8", "float64"):  # a typo, an integer, a dtype no checkpoint runs in
    with pytest.raises(ValueError, match=rf"compute_dtype must be one of .*got '{bad}'"):
      Pi3Config.tiny(compute_dtype=bad)


@pytest.mark.parametrize("index, value, message", [
    ((1, 0, 3, 5, 2), 255.0, r"images \(2, 1, 14, 14, 3\) reach 255 > 1: 0..255\? divide by 255"),
    ((0, 0, 0, 0, 0), -0.2, r"images \(2, 1, 14, 14, 3\) go down to -0.2 < 0"),
    ((0, 0, 7, 1, 1), np.nan, r"images \(2, 1, 14, 14, 3\): 1 non-finite values, the first at "
     r"\(0, 0, 7, 1, 1\)"),
])
def test_an_eager_call_refuses_images_outside_0_1(fixture_model, index, value, message):
  config, params = fixture_model
  images = np.full((2, 1, 14, 14, 3), 0.5, np.float32)
  Pi3(config).apply({"params": params}, images)  # the good ones pass
  images[index] = value
  with pytest.raises(ValueError, match=message):
    Pi3(config).apply({"params": params}, images)


def test_masked_attention_is_attention_over_the_true_keys():
  q, k, v = jax.random.normal(jax.random.key(4), (3, 2, 2, 7, 8))  # (B, heads, T, d)
  keep = np.array([[1, 0, 1, 1, 0, 1, 1], [0, 0, 1, 0, 0, 0, 0]], bool)
  attention = jax.jit(dot_product_attention)
  # Masked keys with logits far above the rest and huge values: they must still weigh exactly 0.
  kept = keep[:, None, :, None]
  masked = attention(q, jnp.where(kept, k, 1e3 * k), jnp.where(kept, v, 1e6), keep)
  none = attention(q, k, v, np.zeros((2, 7), bool))  # no key at all: finite, not NaN
  assert np.isfinite(none).all()
  q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
  for b in range(2):
    logits = np.einsum("hqd,hkd->hqk", q[b], k[b][:, keep[b]]) / np.sqrt(q.shape[-1])
    weights = np.exp(logits - logits.max(-1, keepdims=True))
    alone = np.einsum("hqk,hkd->hqd", weights / weights.sum(-1, keepdims=True), v[b][:, keep[b]])
    np.testing.assert_allclose(masked[b], alone, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("fit_heads, groups", [(2, 3), (4, 2), (1, 6)])
def test_attention_in_head_groups_is_attention(monkeypatch, fit_heads, groups):
  q, k, v = jax.random.normal(jax.random.key(5), (3, 2, 6, 9, 8))  # (B, heads=6, T, d)
  keep = np.ones((2, 9), bool)
  keep[0, 3] = keep[1, :7] = False
  together = jax.jit(dot_product_attention)(q, k, v, keep)
  # A budget of fit_heads heads' logits: equal groups of the largest divisor of 6 that fits.
  monkeypatch.setattr(attention, "CPU_LOGITS_GROUP_BYTES", fit_heads * 4 * 2 * 9 * 9)
  grouped = jax.jit(lambda *a: dot_product_attention(*a))  # a new function: traced afresh
  if jax.default_backend() == "cpu":
    assert grouped.lower(q, k, v, keep).compile().as_text().count(" dot(") == 2 * groups
  np.testing.assert_allclose(grouped(q, k, v, keep), together, rtol=1e-6, atol=1e-7)
  # The backward joins the groups' gradients in one concatenate: no zero-padded full-size copy of
  # q, k and v per group to add up (the transpose of slicing them, 1.4-1.6x the backward's time).
  loss = lambda *a: jnp.sum(jnp.sin(dot_product_attention(*a)))
  grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
  if jax.default_backend() == "cpu":
    assert " pad(" not in grads.lower(q, k, v, keep).compile().as_text()
  monkeypatch.setattr(attention, "CPU_LOGITS_GROUP_BYTES", 2 ** 40)
  for g, r in zip(grads(q, k, v, keep), jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v, keep)):
    np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="reads XLA:CPU's compiled program")
def test_attention_backward_joins_q_k_v_without_zero_pads():
  # q, k, v come out of one fused projection; cut with slices, the backward would zero-pad each
  # one's gradient back to (3, heads, T, d) and add the three up.
  from satjax.models import rope
  module = attention.Attention(num_heads=2, qk_norm=True, rope_base=100.0)
  x = jax.random.normal(jax.random.key(0), (2, 5, 8))  # (B, T, C)
  pos = jnp.broadcast_to(rope.grid_positions(2, 2, 1), (2, 5, 2))
  params = module.init(jax.random.key(1), x, pos)
  loss = lambda p, x: jnp.sum(jnp.sin(module.apply(p, x, pos)))
  compiled = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(params, x).compile()
  assert " pad(" not in compiled.as_text()


def test_rope_rotates_16_bit_queries_in_float32_and_rounds_once():
  # Rounded after every op (as upstream's autocast does), XLA:CPU emitted a convert per op: RoPE
  # took a fifth of Pi3-large's bf16 forward.
  from satjax.models import rope
  x = jax.random.normal(jax.random.key(0), (2, 3, 5, 8), jnp.bfloat16)  # (B, heads, T, d)
  pos = jnp.broadcast_to(rope.grid_positions(2, 2, 1), (2, 5, 2))
  rotated = rope.apply_rope2d(x, pos)
  assert rotated.dtype == jnp.bfloat16
  once = rope.apply_rope2d(x.astype(jnp.float32), pos).astype(jnp.bfloat16)
  np.testing.assert_array_equal(rotated.astype(jnp.float32), once.astype(jnp.float32))


def test_rope_backward_is_the_rotation_back():
  from jax.test_util import check_grads
  from satjax.models import rope
  x = jax.random.normal(jax.random.key(0), (2, 3, 5, 8))  # (B, heads, T, d)
  pos = jnp.broadcast_to(rope.grid_positions(2, 2, 1), (2, 5, 2))
  check_grads(lambda x: rope.apply_rope2d(x, pos), (x,), order=1, modes=("rev",))
  # a rotation's transpose is its inverse: the gradient of <R(x), R(y)> = <x, y> is y
  g = jax.grad(lambda x: jnp.sum(rope.apply_rope2d(x, pos) * rope.apply_rope2d(x[::-1], pos)))(x)
  np.testing.assert_allclose(g, 2 * x[::-1], rtol=1e-5, atol=1e-5)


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



def test_bfloat16_keeps_float32_residual_streams_as_upstream_autocast():
  """Under torch autocast upstream, the encoder's and the trunk's residual streams are float32 (the
  cat with the float32 cls token, the float32 LayerScale and LayerNorm promote them) and only the
  head decoders' are 16-bit: a bfloat16 stream rounds each 0.01-scaled update away."""
  config = dataclasses.replace(Pi3Config.tiny(), compute_dtype="bfloat16")
  p = config.encoder.patch_size
  images = jax.ShapeDtypeStruct((1, 2, p, 2 * p, 3), jnp.float32)
  params = jax.eval_shape(Pi3(config).init, jax.random.key(0), images)["params"]
  _, state = jax.eval_shape(
      lambda p, x: Pi3(config).apply({"params": p}, x, mutable="intermediates"), params, images)
  dtypes = {name: x.dtype for name, x in flat_intermediates(state).items()}
  float32 = ["enc_tokens_in", f"enc_block_{config.encoder.depth - 1}", "x_norm_patchtokens",
             "dec_tokens_in", f"dec_block_{config.dec_depth - 1}", "hidden"]
  assert {name: dtypes[name] for name in float32} == dict.fromkeys(float32, jnp.float32)
  assert dtypes["enc_patch_embed"] == dtypes["point_decoder_out"] == jnp.bfloat16


def test_bfloat16_weights_held_as_read_change_no_output(fixture_model):
  """precision.cast_as_read on Pi3: the leaves the bfloat16 model casts are held in bfloat16 (the
  float32 heads' stay), and the outputs are the same to the bit."""
  config, params = fixture_model
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(1), (1, 2, 2 * p, 2 * p, 3))
  bf16_config = dataclasses.replace(config, compute_dtype="bfloat16")
  held = precision.cast_as_read(lambda p, x: Pi3(bf16_config).apply({"params": p}, x), params,
                                jax.ShapeDtypeStruct(images.shape, images.dtype))
  dtypes = {"/".join(k.key for k in path): x.dtype
            for path, x in jax.tree_util.tree_leaves_with_path(held)}
  assert dtypes["decoder_0/attn/qkv/kernel"] == jnp.bfloat16
  assert dtypes["camera_head/fc_t/kernel"] == jnp.float32  # upstream's float32 heads
  assert sum(d == jnp.bfloat16 for d in dtypes.values()) > len(dtypes) // 2
  ours, theirs = forward(bf16_config, held, images), forward(bf16_config, params, images)
  for name in OUTPUTS:
    np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)

def test_remat_changes_nothing_but_memory():
  tiny = Pi3Config.tiny()
  config = Pi3Config.tiny(dec_depth=2, **{  # every block kind, half the compile time
      name: dataclasses.replace(getattr(tiny, name), depth=1) for name in HEAD_DECODERS})
  p = config.encoder.patch_size
  images = jax.random.uniform(jax.random.key(2), (1, 2, p, 2 * p, 3))
  params = Pi3(config).init(jax.random.key(3), images)["params"]

  def loss(params, config):
    return Pi3(config).apply({"params": params}, images)["points"].sum()

  remat_config = dataclasses.replace(config, remat=True)
  jaxpr = str(jax.make_jaxpr(loss, static_argnums=1)(params, remat_config))
  blocks = config.encoder.depth + config.dec_depth + 3
  assert len(re.findall(r"\b(?:remat\w*|checkpoint)\[", jaxpr)) == blocks
  plain = jax.jit(jax.value_and_grad(loss), static_argnums=1)(params, config)
  remat = jax.jit(jax.value_and_grad(loss), static_argnums=1)(params, remat_config)
  # Same maths, recomputed: equal up to float32 reassociation.
  np.testing.assert_allclose(remat[0], plain[0], rtol=1e-5)
  for a, b in zip(jax.tree.leaves(remat[1]), jax.tree.leaves(plain[1])):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * np.abs(b).max())


def test_a_stacks_blocks_are_traced_once_per_config_and_shape():
  """Every transformer block of the encoder, the trunk and the head decoders is a jitted call
  (flax's lifted jit, whose calls flax names core_fn), and blocks of one config and input shape
  share one trace: the encoder's, the trunk's frame and global blocks, one per head config."""
  config = Pi3Config.tiny()
  p = config.encoder.patch_size
  images = jax.ShapeDtypeStruct((1, 2, 4 * p, 6 * p, 3), jnp.float32)
  closed = jax.make_jaxpr(lambda params, x: Pi3(config).apply({"params": params}, x))(
      convert.param_shapes(config), images)
  calls = [e for e in closed.jaxpr.eqns if e.primitive.name in ("pjit", "jit")
           and e.params["name"] == "core_fn"]
  heads = [getattr(config, name) for name in HEAD_DECODERS]
  assert len(calls) == config.encoder.depth + config.dec_depth + sum(h.depth for h in heads)
  head_configs = {(h.width, h.num_heads, h.mlp_dim) for h in heads}
  assert len({id(e.params["jaxpr"]) for e in calls}) == 3 + len(head_configs)
