"""The satellite-augmented metric model: clone, frozen ground branch, eq. (1), the prior, padded
views, the query view, the ablations, input checks, gradients.

Few XLA compilations on purpose: one forward (B=4, N=3, 28x42 ground, 42x42 satellite, with the
ground-only baseline on), the same at N=2, the "w/o Sat, w/o Correction" ablation and one gradient,
each jitted once and reused; the no-ground-backward check only lowers.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from satjax import geometry, optim
from satjax.data.geo import level_camera_to_world
from satjax.models import convert, satmetric
from satjax.models.heads import OffsetHead, ScaleHead, masked_mean
from satjax.models.pi3 import HEADS, trunk_params
from satjax.models.satmetric import SatMetricConfig

B, N, H, W, S = 4, 3, 28, 42, 42
OUTPUTS = {"local_points", "relative_poses", "conf", "beta", "C_r", "C_t", "delta_points",
           "metric_local_points", "metric_camera_poses", "points_sat", "f_ground", "f_sat", "pi3"}


@pytest.fixture(scope="module")
def pi3_model(pi3_fixtures):
  # Trained-like upstream weights: they mix the views strongly, so view order matters inside Pi3.
  pi3_config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  return convert.load_pi3(pi3_fixtures / "model.safetensors", pi3_config)


@pytest.fixture(scope="module")
def model(pi3_model):
  pi3_config, pi3_params = pi3_model
  config = SatMetricConfig.tiny(pi3=pi3_config, ground_only_baseline=True)
  params = satmetric.init_params(jax.random.key(0), config, pi3_params)
  forward = jax.jit(functools.partial(satmetric.forward, config))
  return config, params, forward


def perturb_heads(params, seed=0, scale=0.3):
  """Random values for the zero-initialised last layers, so every path through the heads is live."""
  keys = iter(jax.random.split(jax.random.key(seed), 32))

  def perturb(params):
    out = dict(params)
    for name, layer in (("beta_head", "proj"), ("offset_head", "out"), ("correction_head", "proj")):
      if name in params:
        out[name] = {**params[name], layer: {
            k: scale * jax.random.normal(next(keys), v.shape) / np.sqrt(v.shape[0])
            for k, v in params[name][layer].items()}}
    return out
  out = perturb(params)
  if "baseline" in params:
    out["baseline"] = perturb(params["baseline"])
  return out


def inputs(seed=1, batch=B):
  k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
  prior = jax.random.uniform(k3, (batch, 3), minval=-1, maxval=1) * jnp.array([20.0, 20.0, np.pi])
  return (jax.random.uniform(k1, (batch, N, H, W, 3)), jax.random.uniform(k2, (batch, S, S, 3)),
          prior, jnp.ones((batch, N), bool))


def split_ground(params):
  """(everything but the ground Pi3, the ground Pi3): what the paper's training differentiates."""
  return {k: v for k, v in params.items() if k != "ground"}, {"ground": params["ground"]}


def points_loss(config, trainable, frozen, images, satellite, prior, view_mask, weights,
                baseline_weight):
  """sum(points_sat * weights) + baseline_weight * the baseline's C_t (if the model has one)."""
  out = satmetric.forward(config, {**frozen, **trainable}, images, satellite,
                          prior, view_mask)
  loss = jnp.sum(out["points_sat"] * weights) / weights.size
  if "baseline" in out:
    loss = loss + baseline_weight * jnp.sum(out["baseline"]["C_t"])
  return loss


@pytest.fixture(scope="module")
def grad_fn(model):
  config, _, _ = model
  return jax.jit(jax.value_and_grad(functools.partial(points_loss, config)))


# ---------------------------------------------------------------------------------------------------
# Parameters: the clone and the frozen ground branch


def test_clone_is_exact_at_init_and_independent_after_one_step(model, grad_fn):
  config, params, _ = model
  assert set(params) == {"ground", "satellite", "fusion", "beta_head", "offset_head",
                         "correction_head", "align", "baseline"}
  assert set(params["baseline"]) == set(satmetric.BASELINE_KEYS)
  # The clone is the trunk: its point/conf/camera heads would feed nothing, so it has none.
  trunk = trunk_params(params["ground"])
  assert set(params["ground"]) - set(trunk) == set(HEADS)
  assert jax.tree.structure(params["satellite"]) == jax.tree.structure(trunk)
  for g, s in zip(jax.tree.leaves(trunk), jax.tree.leaves(params["satellite"])):
    np.testing.assert_array_equal(g, s)
    assert g.unsafe_buffer_pointer() != s.unsafe_buffer_pointer()  # own buffers, not aliases

  ground_before = jax.tree.map(np.array, params["ground"])
  trainable, frozen = split_ground(perturb_heads(params))
  assert set(frozen) == {"ground"} and "ground" not in trainable
  opt = optax.adam(1e-3)
  weights = jax.random.normal(jax.random.key(5), (B, N, H, W, 3))
  _, grads = grad_fn(trainable, frozen, *inputs(), weights, 1.0)
  step = jax.jit(lambda t, g: optax.apply_updates(t, opt.update(g, opt.init(t), t)[0]))
  new = {**frozen, **step(trainable, grads)}

  jax.tree.map(np.testing.assert_array_equal, new["ground"], ground_before)
  for name, sub in new["satellite"].items():  # every leaf of the clone moves
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(sub),
                                                      jax.tree.leaves(ground_before[name]))]
    assert all(moved), (name, moved)


# ---------------------------------------------------------------------------------------------------
# Eq. (1) and the rotations (pure functions, no model)


def _random_poses(rng, shape):
  k1, k2 = jax.random.split(rng)
  R = geometry.rotation_from_6d(jax.random.normal(k1, (*shape, 6)))
  return geometry.make_pose(R, jax.random.normal(k2, (*shape, 3)))


@pytest.mark.parametrize("mode", ["similarity", "paper"])
def test_composition_is_eq1(mode):
  ks = jax.random.split(jax.random.key(7), 6)
  X = jax.random.normal(ks[0], (2, 3, 4, 5, 3))
  dX = 0.1 * jax.random.normal(ks[1], X.shape)
  T = geometry.relative_to_first(_random_poses(ks[2], (2, 3)))
  beta = jnp.exp(jax.random.normal(ks[3], (2,)))
  C = _random_poses(ks[4], (2,))
  C_r, C_t = C[:, :3, :3], C[:, :3, 3]

  out = satmetric.compose_metric(X, T, dX, beta, C_r, C_t, mode)
  n = lambda a: np.asarray(a, np.float64)
  Xn, dXn, Tn, bn, Crn, Ctn = map(n, (X, dX, T, beta, C_r, C_t))
  Xp = bn[:, None, None, None, None] * (Xn + dXn)
  Rp = np.einsum("bij,bnjk->bnik", Crn, Tn[..., :3, :3])
  tp = bn[:, None, None] * Tn[..., :3, 3]
  tp = (np.einsum("bij,bnj->bni", Crn, tp) if mode == "similarity" else tp) + Ctn[:, None]
  np.testing.assert_allclose(out["metric_local_points"], Xp, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(out["metric_camera_poses"][..., :3, :3], Rp, atol=1e-5)
  np.testing.assert_allclose(out["metric_camera_poses"][..., :3, 3], tp, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(out["metric_camera_poses"][..., 3, :],
                                np.broadcast_to([0, 0, 0, 1.], (2, 3, 4)))
  sat = np.einsum("bnij,bnhwj->bnhwi", Rp, Xp) + tp[:, :, None, None]
  np.testing.assert_allclose(out["points_sat"], sat, rtol=1e-4, atol=1e-4)

  # dX = 0 gives X' = beta X exactly (bit for bit).
  zero = satmetric.compose_metric(X, T, jnp.zeros_like(X), beta, C_r, C_t, mode)
  np.testing.assert_array_equal(zero["metric_local_points"], beta[:, None, None, None, None] * X)
  # The first view is the reference: both forms put camera 0 at C.
  np.testing.assert_allclose(zero["metric_camera_poses"][:, 0], C, atol=1e-5)
  if mode == "similarity":
    # ... and with dX = 0 the whole reconstruction is C o beta o (Pi3's first-camera-frame points).
    world = np.einsum("bnij,bnhwj->bnhwi", Tn[..., :3, :3], Xn) + Tn[:, :, None, None, :3, 3]
    expect = bn[:, None, None, None, None] * np.einsum("bij,bnhwj->bnhwi", Crn, world)
    np.testing.assert_allclose(zero["points_sat"], expect + Ctn[:, None, None, None], atol=1e-4)


def test_relative_poses_pin_the_first_view():
  P = _random_poses(jax.random.key(8), (2, 3))
  T = geometry.relative_to_first(P)
  np.testing.assert_allclose(T[:, 0], np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-5)
  np.testing.assert_allclose(np.asarray(P[:, :1]) @ np.asarray(T), P, atol=1e-5)  # T_1 T_i' = T_i


def test_rotation_parametrisations_are_proper():
  x = 3 * jax.random.normal(jax.random.key(9), (64, 6))
  R6 = geometry.rotation_from_6d(x)
  assert geometry.is_rotation(R6)
  np.testing.assert_allclose(geometry.rotation_from_6d(jnp.array(geometry.IDENTITY_6D)), np.eye(3),
                             atol=1e-7)
  for degenerate in ((1.0, 0, 0, 2.0, 0, 0), (0.0, 0, 0, 0, 1.0, 0)):  # a2 parallel to a1; a1 = 0
    grad = jax.grad(lambda v: jnp.sum(geometry.rotation_from_6d(v) ** 3))(jnp.array(degenerate))
    assert np.all(np.isfinite(grad)), (degenerate, grad)
  yaw = jax.random.uniform(jax.random.key(10), (64,), minval=-4, maxval=4)
  Rz = geometry.yaw_rotation(yaw)
  assert geometry.is_rotation(Rz)
  np.testing.assert_allclose(Rz[:, :, 2], np.broadcast_to([0, 0, 1.], (64, 3)), atol=1e-7)
  np.testing.assert_allclose(Rz[:, 1, 0], np.sin(yaw), atol=1e-6)  # counter-clockwise about +z
  axes = np.array(geometry.CAMERA_TO_SATELLITE_AXES)
  assert geometry.is_rotation(axes)
  np.testing.assert_allclose(axes @ [0, 0, 1.], [1, 0, 0])   # forward -> +x
  np.testing.assert_allclose(axes @ [0, 1, 0.], [0, 0, -1])  # image-down -> down
  np.testing.assert_allclose(axes @ [1, 0, 0.], [0, -1, 0])  # image-right -> -y
  # R_z(yaw) turns it into the level camera of the contract with that yaw.
  for psi in (-np.pi, -2.0, 0.0, 0.7, np.pi / 2, 3.1):
    np.testing.assert_allclose(np.asarray(geometry.yaw_rotation(jnp.float32(psi))) @ axes,
                               level_camera_to_world((0, 0), 0, psi)[:3, :3], atol=1e-6)


def level_cameras(prior, height):
  return np.stack([level_camera_to_world(p[:2], height, p[2]) for p in np.asarray(prior)])


@pytest.mark.parametrize("rotation", ["yaw", "6d", "prior"])
def test_offset_head_starts_at_the_prior_and_offsets_in_its_heading_frame(rotation):
  feats = jax.random.normal(jax.random.key(11), (8, 5, 16))
  head = OffsetHead(32, rotation)
  prior = jnp.stack([jnp.linspace(-30, 30, 8), jnp.linspace(5, -5, 8),
                     jnp.array([-np.pi, -3.1, -1.0, 0.0, 0.5, 2.0, 3.1, np.pi])], axis=-1)
  params = head.init(jax.random.key(12), feats, prior)["params"]
  # Zero-init: C is the level camera at (x, y, height_prior) with the prior yaw, exactly.
  C_r, C_t = head.apply({"params": params}, feats, prior)
  expect = level_cameras(prior, 1.65)
  np.testing.assert_allclose(C_r, expect[:, :3, :3], atol=1e-6)
  np.testing.assert_allclose(C_t, expect[:, :3, 3], atol=1e-5)
  # A raw translation (1, 0, 0) is translation_scale metres along the prior heading.
  forward_only = jax.tree.map(jnp.zeros_like, params["out"])
  forward_only["bias"] = forward_only["bias"].at[-3].set(1.0)
  _, C_t = head.apply({"params": {**params, "out": forward_only}}, feats, prior)
  yaw = np.asarray(prior[:, 2])
  np.testing.assert_allclose(C_t - expect[:, :3, 3],
                             10 * np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], -1), atol=1e-5)
  # Random last layer: always a proper rotation; yaw mode stays a rotation about gravity.
  params["out"]["kernel"] = 2 * jax.random.normal(jax.random.key(13), params["out"]["kernel"].shape)
  C_r, _ = head.apply({"params": params}, feats, prior)
  assert geometry.is_rotation(C_r)
  R_head = np.asarray(C_r) @ np.array(geometry.CAMERA_TO_SATELLITE_AXES).T  # R_z(prior) R_head
  about_z = (np.abs(R_head[:, 2, :] - [0, 0, 1]).max() < 1e-5
             and np.abs(R_head[:, :, 2] - [0, 0, 1]).max() < 1e-5)
  assert about_z == (rotation in ("yaw", "prior"))
  if rotation == "prior":  # orientation known: C_r is the prior's, whatever the weights
    np.testing.assert_allclose(C_r, expect[:, :3, :3], atol=1e-6)


def test_scale_head_starts_at_the_prior_and_stays_positive():
  feats = jax.random.normal(jax.random.key(14), (3, 7, 16))
  head = ScaleHead(4.0)
  params = head.init(jax.random.key(15), feats)["params"]
  np.testing.assert_allclose(head.apply({"params": params}, feats), [4.0] * 3, rtol=1e-6)
  params["proj"]["kernel"] = 10 * jnp.ones_like(params["proj"]["kernel"])
  beta = head.apply({"params": params}, feats)
  assert np.all(beta > 0) and not np.allclose(beta, 4.0)


def test_masked_mean_ignores_masked_tokens():
  tokens = jax.random.normal(jax.random.key(16), (2, 6, 4))
  mask = np.array([[1, 1, 0, 1, 0, 0], [0, 0, 0, 0, 0, 1]], bool)
  garbage = tokens.at[~mask].set(1e6)
  pooled = masked_mean(garbage, mask)
  for b in range(2):
    np.testing.assert_allclose(pooled[b], np.asarray(tokens)[b][mask[b]].mean(0), rtol=1e-6)
  np.testing.assert_allclose(masked_mean(tokens), tokens.mean(1), rtol=1e-6)


# ---------------------------------------------------------------------------------------------------
# The full model


def test_init_outputs_are_the_prior_and_dx_zero(model):
  config, params, forward = model
  images, satellite, prior, view_mask = inputs()
  prior = prior.at[:, 2].set(jnp.array([np.pi, -np.pi, 3.14159, -3.14159]))  # yaw near +-pi
  out = forward(params, images, satellite, prior, view_mask)
  assert set(out) == OUTPUTS | {"baseline"}
  assert set(out["baseline"]) == {"beta", "C_r", "C_t"}
  np.testing.assert_allclose(out["beta"], config.beta_prior, rtol=1e-6)
  np.testing.assert_array_equal(out["delta_points"], 0.0)
  np.testing.assert_array_equal(out["local_points"], out["pi3"]["local_points"])
  np.testing.assert_array_equal(out["metric_local_points"],
                                out["beta"][:, None, None, None, None] * out["local_points"])
  # C is the prior, in the contract's convention: the query camera is the level camera there.
  expect = level_cameras(prior, config.height_prior)
  np.testing.assert_allclose(out["metric_camera_poses"][:, 0], expect, atol=1e-5)
  np.testing.assert_allclose(out["C_r"], expect[:, :3, :3], atol=1e-6)
  np.testing.assert_allclose(out["baseline"]["C_t"], expect[:, :3, 3], atol=1e-5)
  np.testing.assert_allclose(out["baseline"]["beta"], config.beta_prior, rtol=1e-6)
  assert out["f_ground"].shape == (B, N, H, W, config.align_dim)
  assert out["f_sat"].shape == (B, S, S, config.align_dim)
  assert out["points_sat"].shape == (B, N, H, W, 3) and out["metric_camera_poses"].shape == (B, N, 4, 4)


def _rows(out, i):
  return jax.tree.map(lambda x: np.asarray(x[i]), out)


def test_query_view_padded_views_and_the_set_of_other_views(model):
  """View 0 is the query: permuting views 1..N-1 (with their masks) leaves beta and C unchanged and
  permutes the per-view outputs; moving another view into slot 0 changes C; a padded view changes
  nothing on the real views, for the full model and the ground-only baseline alike.
  """
  config, params, forward = model
  params = perturb_heads(params)
  # A trained-like query marker, not its N(0, 0.02) init: at init, how far moving a view into slot
  # 0 moves C depends on the base's features (the baseline's C: 3e-3 on one fixture Pi3, 7e-4 on
  # another); at N(0, 1) it is 1e-2 or more, far above the rounding the equalities here allow.
  for tree in (params, params["baseline"]):
    embed = tree["fusion"]["query_view_embed"]
    tree["fusion"] = {**tree["fusion"],
                      "query_view_embed": jax.random.normal(jax.random.key(21), embed.shape)}
  x, s, prior, mask = inputs()
  x, s, prior = x[:1], jnp.broadcast_to(s[:1], (B, S, S, 3)), jnp.broadcast_to(prior[:1], (B, 3))
  garbage = 5 * jax.random.normal(jax.random.key(20), x[:, 0].shape)
  tail, swap = np.array([0, 2, 1]), np.array([1, 0, 2])
  padded = x.at[:, 2].set(garbage)
  batch = jnp.concatenate([x, x[:, tail], x[:, swap], padded])
  mask = mask.at[3, 2].set(False)
  o = _rows(forward(params, batch, s, prior, mask), slice(None))
  per_view = ("delta_points", "metric_local_points", "conf", "f_ground", "metric_camera_poses",
              "points_sat", "local_points")
  # 1e-5 of each output's magnitude: metric points reach ~20 m (points_sat: around a prior up to
  # 20 m away), where 1e-5 absolute is a few float32 ulps; a small coordinate in such an array
  # carries the array's rounding, not its own.
  close = lambda a, b, err_msg="": np.testing.assert_allclose(
      a, b, rtol=1e-5, atol=1e-5 * max(1.0, float(np.abs(b).max())), err_msg=err_msg)

  C = lambda o, i: np.concatenate([o["C_r"][i].ravel(), o["C_t"][i]])
  base_C = lambda o, i: np.concatenate([o["baseline"]["C_r"][i].ravel(), o["baseline"]["C_t"][i]])
  for get in (lambda o, i: o["beta"][i], C, lambda o, i: o["baseline"]["beta"][i], base_C):
    close(get(o, 1), get(o, 0))
  for name in per_view:
    np.testing.assert_allclose(o[name][1], o[name][0][tail], rtol=1e-4, atol=2e-4, err_msg=name)
  # The query-view embedding tells the fusion which view C belongs to.
  assert np.abs(C(o, 2) - C(o, 0)).max() > 1e-3
  assert np.abs(base_C(o, 2) - base_C(o, 0)).max() > 1e-3

  # Padding: row 3 is the 2-view sample [x0, x1] plus garbage; without it, the same numbers.
  two = _rows(forward(params, x[:, :2], s[:1], prior[:1], np.ones((1, 2), bool)), 0)
  row = _rows(o, 3)
  for name in ("beta", "C_r", "C_t"):
    close(row[name], two[name], err_msg=name)
    close(row["baseline"][name], two["baseline"][name], err_msg=f"baseline {name}")
  for name in per_view + ("relative_poses",):
    close(row[name][:2], two[name], err_msg=name)
  close(row["f_sat"], two["f_sat"])
  assert np.abs(two["beta"] - o["beta"][0]) > 1e-4 * o["beta"][0]  # view 2 mattered when real

  # Permuting views 1..N-1 together with their masks: the padded view moves to slot 1.
  moved = forward(params, jnp.broadcast_to(padded[:, [0, 2, 1]], batch.shape), s, prior,
                  jnp.broadcast_to(np.array([True, False, True]), (B, N)))
  moved = _rows(moved, 0)
  for name in ("beta", "C_r", "C_t"):
    close(moved[name], row[name], err_msg=name)
    close(moved["baseline"][name], row["baseline"][name], err_msg=f"baseline {name}")
  for name in per_view:
    close(moved[name][[0, 2]], row[name][:2], err_msg=name)


def test_gradients_reach_heads_fusion_and_satellite_clone(model, grad_fn):
  config, params, _ = model
  trainable, frozen = split_ground(perturb_heads(params, seed=1))
  args = inputs(seed=2)
  weights = jax.random.normal(jax.random.key(6), (B, N, H, W, 3))
  loss, grads = grad_fn(trainable, frozen, *args, weights, 0.0)
  assert np.isfinite(loss)
  norm = lambda tree: float(optax.tree.norm(tree))
  for name in ("beta_head", "offset_head", "correction_head", "fusion"):
    assert norm(grads[name]) > 0, name
  for path in (("beta_head", "proj"), ("offset_head", "out"), ("correction_head", "proj"),
               ("fusion", "sat_proj"), ("fusion", "ground_proj"), ("fusion", "query_view_embed"),
               ("satellite", "encoder", "patch_embed"), ("satellite", "decoder_3")):
    node = grads
    for key in path:
      node = node[key]
    assert norm(node) > 0, path
  assert all(np.isfinite(x).all() for x in jax.tree.leaves(grads))
  # The baseline learns from its own loss only, and its loss reaches nothing else.
  assert norm(grads["baseline"]) == 0
  _, grads = grad_fn(trainable, frozen, *args, 0 * weights, 1.0)
  assert norm(grads["baseline"]["offset_head"]) > 0 and norm(grads["baseline"]["fusion"]) > 0
  assert norm({k: v for k, v in grads.items() if k != "baseline"}) == 0


def test_every_fusion_leaf_trains_in_its_stage(model, grad_fn):
  """With optim's default groups each fusion leaf gets a gradient in the stage that trains it. In
  stage 1 D_dX is at its zero init, so F~_G's own part of the fusion (the last layer's ground
  update, the ground norm) gets none: it must be D_dX's stage-2 group, not stage 1's."""
  config, params, _ = model
  trainable, frozen = split_ground(perturb_heads(params, seed=7))
  labels = optim.group_labels(optim.OptimConfig(), {**frozen, **trainable})
  stage = {name: g.stage for name, g in optim.OptimConfig().groups}
  weights = jax.random.normal(jax.random.key(8), (B, N, H, W, 3))
  stage1 = {**trainable, "correction_head": jax.tree.map(jnp.zeros_like,
                                                          trainable["correction_head"])}
  _, g1 = grad_fn(stage1, frozen, *inputs(seed=9), weights, 0.0)
  _, g2 = grad_fn(trainable, frozen, *inputs(seed=9), weights, 0.0)
  g1, g2 = optim.flat({"fusion": g1["fusion"]}), optim.flat({"fusion": g2["fusion"]})
  for path in g1:
    live = g1 if stage[labels[path]] == "stage1" else g2
    assert np.abs(live[path]).max() > 0, (path, labels[path])
  idle_in_stage1 = [k for k, v in g1.items() if not np.abs(v).max() > 0]
  assert f"fusion/layers_{config.fusion_layers - 1}/correction_attn/q/kernel" in idle_in_stage1
  assert {labels[k] for k in idle_in_stage1} == {"correction"}


def test_ablations_drop_their_modules_and_the_baseline_is_the_ground_only_model(model, pi3_model):
  """use_satellite=False, use_correction=False: no clone, no f_sat, dX = 0, and with the same
  fusion and head params its beta and C are the full model's in-run baseline, number for number."""
  full_config, full_params, full_forward = model
  _, pi3_params = pi3_model
  config = dataclasses.replace(full_config, use_satellite=False, use_correction=False,
                               ground_only_baseline=False)
  params = satmetric.init_params(jax.random.key(0), config, pi3_params)
  assert set(params) == {"ground", "fusion", "beta_head", "offset_head", "align"}
  full_params = perturb_heads(full_params, seed=3)
  params.update(full_params["baseline"])
  assert (jax.tree.structure(params["fusion"])
          == jax.tree.structure(full_params["baseline"]["fusion"]))
  images, satellite, prior, mask = inputs(seed=4)
  mask = mask.at[1, 2].set(False)
  out = jax.jit(functools.partial(satmetric.forward, config))(params, images, None, prior, mask)
  assert set(out) == OUTPUTS - {"f_sat"}
  np.testing.assert_array_equal(out["delta_points"], 0.0)
  full = full_forward(full_params, images, satellite, prior, mask)["baseline"]
  for name in ("beta", "C_r", "C_t"):
    np.testing.assert_allclose(out[name], full[name], rtol=1e-5, atol=1e-5, err_msg=name)
  assert np.abs(out["beta"] - config.beta_prior).max() > 1e-3  # the perturbed heads are live
  assert "correction_head" not in satmetric.init_params(
      jax.random.key(0), dataclasses.replace(full_config, use_correction=False), pi3_params)


def test_config_round_trip_and_its_errors():
  config = SatMetricConfig.tiny(use_correction=False, ground_only_baseline=True, rotation="6d")
  assert SatMetricConfig.from_dict(config.to_dict()) == config
  old = {**config.to_dict(), "satellite_size": 42}
  del old["satellite_input_size"]
  with pytest.raises(ValueError, match="satellite_size is now satellite_input_size"):
    SatMetricConfig.from_dict(old)
  for size in (40, 0):
    with pytest.raises(ValueError, match="satellite_input_size must be a multiple of 14 and > 0"):
      SatMetricConfig.tiny(satellite_input_size=size)
  # beta = exp(. + log beta_prior): 0 gave beta 0 and a negative prior NaN, accepted silently.
  for name, value in (("beta_prior", 0.0), ("beta_prior", -10.0), ("beta_prior", float("nan")),
                      ("translation_scale", 0.0)):
    with pytest.raises(ValueError, match=f"{name} must be a finite number > 0"):
      SatMetricConfig.tiny(**{name: value})
  with pytest.raises(ValueError, match="height_prior must be finite"):
    SatMetricConfig.tiny(height_prior=float("inf"))
  with pytest.raises(ValueError, match="fusion_dim 30 must be a multiple of fusion_heads 4"):
    SatMetricConfig.tiny(fusion_dim=30, fusion_heads=4)
  with pytest.raises(ValueError, match="fusion_layers must be >= 1 .* got 0"):
    SatMetricConfig.tiny(fusion_layers=0)
  with pytest.raises(ValueError, match="use_satellite=False the model is that baseline"):
    SatMetricConfig.tiny(use_satellite=False, ground_only_baseline=True)


# ---------------------------------------------------------------------------------------------------
# Input checks: the shapes in forward (before any work: params={} would fail next), the values on
# the host.


def _good():
  return (np.zeros((B, N, H, W, 3), np.float32), np.zeros((B, S, S, 3), np.float32),
          np.zeros((B, 3), np.float32), np.ones((B, N), bool))


@pytest.mark.parametrize("arg, value, message", [
    (0, np.zeros((B, N, 3, H, W), np.float32),
     r"images must be \(B, N, H, W, 3\).*got \(4, 3, 3, 28, 42\); it looks channels-first: "
     r"move axis 2 last"),  # N = 3 views: not axis 1
    (0, np.zeros((B, H, W, 3), np.float32), r"images must be .*a single view is images\[:, None\]"),
    (0, np.zeros((B, N, H, W, 3), np.uint8),
     r"images \(4, 3, 28, 42, 3\) has dtype uint8.*divide by 255"),
    (0, np.zeros((B, N, 30, W, 3), np.float32), r"multiples of 14.*nearest valid size is 28x42"),
    # Empty axes passed the checks and crashed in the attention (integer modulo by zero).
    (0, np.zeros((B, 0, H, W, 3), np.float32), r"images \(4, 0, 28, 42, 3\) is empty"),
    (0, np.zeros((B, N, 0, W, 3), np.float32), r"images \(4, 3, 0, 42, 3\) is empty"),
    (1, np.zeros((B, 0, 0, 3), np.float32),
     r"satellite must be \(B, S, S, 3\).*got \(4, 0, 0, 3\)"),
    (1, np.zeros((B, 3, S, S), np.float32),
     r"satellite must be \(B, S, S, 3\).*got \(4, 3, 42, 42\); it looks channels-first: "
     r"move axis 1 last"),
    (1, np.zeros((B, S, 56, 3), np.float32), r"satellite must be \(B, S, S, 3\), a square"),
    (1, np.zeros((B, S, S, 3), np.uint8),
     r"satellite \(4, 42, 42, 3\) has dtype uint8.*divide by 255"),
    (1, np.zeros((2, S, S, 3), np.float32),
     r"images \(4, 3, 28, 42, 3\) and satellite \(2, 42, 42, 3\) have different batch sizes"),
    (2, np.zeros((B,), np.float32),
     r"prior must be \(B, 3\) = \(4, 3\), the \(x, y, yaw\).*got \(4,\)"),
    (3, np.ones((B, N), np.float32),
     r"view_mask must be \(B, N\) = \(4, 3\) bool; got \(4, 3\) float32"),
    (3, np.ones((B, N + 1), bool),
     r"view_mask must be \(B, N\) = \(4, 3\) bool; got \(4, 4\) bool"),
])
def test_forward_names_the_bad_argument_and_its_shape(arg, value, message):
  args = list(_good())
  args[arg] = value
  with pytest.raises(ValueError, match=message):
    satmetric.forward(SatMetricConfig.tiny(), {}, *args)


def test_without_the_satellite_forward_ignores_it():
  images, _, prior, mask = _good()
  with pytest.raises(KeyError):  # past the checks: the (empty) params are all that is missing
    satmetric.forward(SatMetricConfig.tiny(use_satellite=False), {}, images, None, prior, mask)


@pytest.mark.parametrize("arg, index, value, message", [
    (0, (0, 1, 2, 3, 0), np.nan, r"images \(4, 3, 28, 42, 3\): 1 non-finite values, the first at "
     r"\(0, 1, 2, 3, 0\)"),
    (0, (1, 0, 0, 0, 0), 255.0,
     r"images \(4, 3, 28, 42, 3\) reach 255 > 1: 0..255\? divide by 255"),
    (1, (0, 0, 0, 0), -0.5, r"satellite \(4, 42, 42, 3\) go down to -0.5 < 0"),
    (2, (3, 2), np.inf, r"prior \(4, 3\): 1 non-finite values"),
    (3, (1, 0), False, r"view_mask\[:, 0\] must be True .* False for samples \[1\]"),
])
def test_check_input_values_names_the_bad_argument(arg, index, value, message):
  args = list(_good())
  satmetric.check_input_values(*args)  # the good ones pass
  args[arg][index] = value
  with pytest.raises(ValueError, match=message):
    satmetric.check_input_values(*args)
  with pytest.raises(ValueError, match=message):  # an eager forward checks its values itself
    satmetric.forward(SatMetricConfig.tiny(), {}, *args)
  # Under jit the values are the caller's to check: tracing gets past the checks, to the
  # (empty) params.
  with pytest.raises(KeyError):
    jax.jit(functools.partial(satmetric.forward, SatMetricConfig.tiny(), {}))(*args)


def test_alignment_features_resolve_single_pixels(model):
  # The pixel level of AlignmentFPN: what it adds to the change of the features when one ground
  # and one satellite pixel change is that pixel's 3x3 neighbourhood exactly (a 3x3 conv, then
  # 1x1 maps), nonzero there; the encoder levels' share is the same with and without it.
  config, params, forward = model
  images, satellite, prior, view_mask = inputs(batch=1)
  moved = images.at[0, 1, 10, 20].add(0.4), satellite.at[0, 17, 9].add(0.4)
  no_pixels = {**params, "align": {**params["align"], "pixels_proj": {
      **params["align"]["pixels_proj"],
      "kernel": jnp.zeros_like(params["align"]["pixels_proj"]["kernel"])}}}

  def change(p):
    a, b = forward(p, images, satellite, prior, view_mask), forward(p, *moved, prior, view_mask)
    return (np.asarray(b["f_ground"] - a["f_ground"])[0, 1], np.asarray(b["f_sat"] - a["f_sat"])[0])

  for with_, without, (i, j) in zip(change(params), change(no_pixels), ((10, 20), (17, 9))):
    size = np.linalg.norm(with_ - without, axis=-1)  # (H, W)
    assert size[i, j] > 1e-2
    outside = size.copy()
    outside[i - 1:i + 2, j - 1:j + 2] = 0
    assert outside.max() < 1e-5 * size[i, j] + 1e-6, outside.max()
