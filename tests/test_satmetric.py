"""The satellite-augmented metric model: clone, frozen ground branch, eq. (1), invariances, gradients.

Few XLA compilations on purpose: one forward (B=4, N=3, 28x42 ground, 42x42 satellite) and one
gradient, each jitted once at module level and reused; the no-ground-backward check only lowers.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from satjax import geometry
from satjax.models import convert, satmetric
from satjax.models.heads import OffsetHead, ScaleHead
from satjax.models.pi3 import Pi3
from satjax.models.satmetric import SatMetricConfig

B, N, H, W, S = 4, 3, 28, 42, 42


@pytest.fixture(scope="module")
def model(pi3_fixtures):
  # Trained-like upstream weights: they mix the views strongly, so view order matters inside Pi3.
  pi3_config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  _, pi3_params = convert.load_pi3(pi3_fixtures / "model.safetensors", pi3_config)
  config = SatMetricConfig.tiny(pi3=pi3_config)
  params = satmetric.init_params(jax.random.key(0), config, pi3_params)
  forward = jax.jit(functools.partial(satmetric.forward, config))
  return config, params, forward


def perturb_heads(params, seed=0, scale=0.3):
  """Random values for the zero-initialised last layers, so every path through the heads is live."""
  out = dict(params)
  keys = iter(jax.random.split(jax.random.key(seed), 16))
  for name, layer in (("beta_head", "proj"), ("offset_head", "out"), ("correction_head", "proj")):
    head = jax.tree.map(lambda x: x, params[name])
    head[layer] = {k: scale * jax.random.normal(next(keys), v.shape) / np.sqrt(v.shape[0])
                   for k, v in params[name][layer].items()}
    out[name] = head
  return out


def inputs(seed=1):
  k1, k2 = jax.random.split(jax.random.key(seed))
  return jax.random.uniform(k1, (B, N, H, W, 3)), jax.random.uniform(k2, (B, S, S, 3))


def points_loss(config, trainable, frozen, images, satellite, weights):
  out = satmetric.forward(config, satmetric.merge_params(trainable, frozen), images, satellite)
  return jnp.sum(out["points_sat"] * weights) / weights.size


@pytest.fixture(scope="module")
def grad_fn(model):
  config, _, _ = model
  return jax.jit(jax.value_and_grad(functools.partial(points_loss, config)))


# ---------------------------------------------------------------------------------------------------
# Parameters: the clone and the frozen ground branch


def test_clone_is_exact_at_init_and_independent_after_one_step(model, grad_fn):
  config, params, _ = model
  assert set(params) == {"ground", "satellite", "fusion", "beta_head", "offset_head",
                         "correction_head", "align"}
  assert jax.tree.structure(params["satellite"]) == jax.tree.structure(params["ground"])
  for g, s in zip(jax.tree.leaves(params["ground"]), jax.tree.leaves(params["satellite"])):
    np.testing.assert_array_equal(g, s)
    assert g.unsafe_buffer_pointer() != s.unsafe_buffer_pointer()  # own buffers, not aliases

  ground_before = jax.tree.map(np.array, params["ground"])
  trainable, frozen = satmetric.split_trainable(perturb_heads(params))
  assert set(frozen) == {"ground"} and "ground" not in trainable
  opt = optax.adam(1e-3)
  images, satellite = inputs()
  weights = jax.random.normal(jax.random.key(5), (B, N, H, W, 3))
  _, grads = grad_fn(trainable, frozen, images, satellite, weights)
  step = jax.jit(lambda t, g: optax.apply_updates(t, opt.update(g, opt.init(t), t)[0]))
  new = satmetric.merge_params(step(trainable, grads), frozen)

  jax.tree.map(np.testing.assert_array_equal, new["ground"], ground_before)
  # Every trunk leaf moves; the satellite's own point/conf/camera heads feed nothing and stay put.
  for name, sub in new["satellite"].items():
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(sub),
                                                      jax.tree.leaves(ground_before[name]))]
    trunk = name in ("encoder", "register_token") or name.startswith("decoder_")
    assert all(moved) if trunk else not any(moved), (name, moved)


def _flops(fn, *args) -> float:
  # Cost of the HLO that JAX emits (before XLA optimises): every op the autodiff wrote is counted.
  return jax.jit(fn).lower(*args).cost_analysis()["flops"]


def test_backward_does_no_work_for_the_ground_branch(model):
  """grad w.r.t. *all* params costs what grad w.r.t. the trainable subtree costs.

  If the ground Pi3 were differentiated (no stop_gradient), the full gradient would add its backward,
  about twice its forward; the test demands the difference be under 5 % of one ground forward.
  """
  config, params, _ = model
  images = jax.random.uniform(jax.random.key(3), (1, 2, H, W, 3))
  satellite = jax.random.uniform(jax.random.key(4), (1, S, S, 3))
  weights = jnp.ones((1, 2, H, W, 3))
  trainable, frozen = satmetric.split_trainable(params)

  def loss_all(all_params):
    return points_loss(config, *satmetric.split_trainable(all_params), images, satellite, weights)

  fwd = _flops(loss_all, params)
  grad_trainable = _flops(jax.grad(lambda t: points_loss(config, t, frozen, images, satellite,
                                                         weights)), trainable)
  grad_all = _flops(jax.grad(loss_all), params)
  ground_fwd = _flops(lambda p: Pi3(config.pi3).apply({"params": p}, images)["points"].sum(),
                      params["ground"])
  assert grad_trainable > fwd * 1.2  # a real backward is there (satellite clone, fusion, heads)
  assert abs(grad_all - grad_trainable) < 0.05 * ground_fwd, (grad_all, grad_trainable, ground_fwd)

  # And the gradient for the ground params is identically zero (symbolic zeros, no computation).
  jaxpr = jax.make_jaxpr(jax.grad(loss_all))(params)
  ground_out = jax.tree.leaves(jax.tree.unflatten(jax.tree.structure(params),
                                                  jaxpr.jaxpr.outvars)["ground"])
  producers = {id(v): e for e in jaxpr.jaxpr.eqns for v in e.outvars}
  for v in ground_out:
    eqn = producers.get(id(v))
    assert eqn is None or eqn.primitive.name == "broadcast_in_dim", eqn  # zeros, or a literal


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
  # The first view is the reference: both forms put camera 1 at C.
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
  yaw = jax.random.uniform(jax.random.key(10), (64,), minval=-4, maxval=4)
  Rz = geometry.yaw_rotation(yaw)
  assert geometry.is_rotation(Rz)
  np.testing.assert_allclose(Rz[:, :, 2], np.broadcast_to([0, 0, 1.], (64, 3)), atol=1e-7)
  np.testing.assert_allclose(Rz[:, 1, 0], np.sin(yaw), atol=1e-6)  # counter-clockwise about +z
  axes = np.array(geometry.CAMERA_TO_SATELLITE_AXES)
  assert geometry.is_rotation(axes)
  np.testing.assert_allclose(axes @ [0, 0, 1.], [0, 1, 0])   # forward -> north
  np.testing.assert_allclose(axes @ [0, 1, 0.], [0, 0, -1])  # image-down -> down


@pytest.mark.parametrize("rotation", ["yaw", "6d"])
def test_offset_head_rotations(rotation):
  feats = jax.random.normal(jax.random.key(11), (8, 5, 16))
  head = OffsetHead(32, rotation)
  params = head.init(jax.random.key(12), feats)["params"]
  prior = jnp.linspace(-0.5, 0.5, 8)
  axes = np.array(geometry.CAMERA_TO_SATELLITE_AXES)
  # Zero-init: C is the prior pose exactly.
  C_r, C_t = head.apply({"params": params}, feats, prior)
  np.testing.assert_allclose(C_r, np.asarray(geometry.yaw_rotation(prior)) @ axes, atol=1e-6)
  np.testing.assert_allclose(C_t, np.broadcast_to([0, 0, 1.65], (8, 3)), atol=1e-7)
  # Random last layer: always a proper rotation; yaw mode stays a rotation about gravity.
  params["out"]["kernel"] = 2 * jax.random.normal(jax.random.key(13), params["out"]["kernel"].shape)
  C_r, _ = head.apply({"params": params}, feats, prior)
  assert geometry.is_rotation(C_r)
  R_head = np.asarray(C_r) @ axes.T  # R_z(prior) R_head
  about_z = (np.abs(R_head[:, 2, :] - [0, 0, 1]).max() < 1e-5
             and np.abs(R_head[:, :, 2] - [0, 0, 1]).max() < 1e-5)
  assert about_z == (rotation == "yaw")


def test_scale_head_starts_at_the_prior_and_stays_positive():
  feats = jax.random.normal(jax.random.key(14), (3, 7, 16))
  head = ScaleHead(4.0)
  params = head.init(jax.random.key(15), feats)["params"]
  np.testing.assert_allclose(head.apply({"params": params}, feats), [4.0] * 3, rtol=1e-6)
  params["proj"]["kernel"] = 10 * jnp.ones_like(params["proj"]["kernel"])
  beta = head.apply({"params": params}, feats)
  assert np.all(beta > 0) and not np.allclose(beta, 4.0)


# ---------------------------------------------------------------------------------------------------
# The full model


def test_init_outputs_are_the_prior_and_dx_zero(model):
  config, params, forward = model
  images, satellite = inputs()
  out = forward(params, images, satellite)
  np.testing.assert_allclose(out["beta"], config.beta_prior, rtol=1e-6)
  np.testing.assert_array_equal(out["delta_points"], 0.0)
  np.testing.assert_array_equal(out["metric_local_points"],
                                out["beta"][:, None, None, None, None] * out["pi3"]["local_points"])
  np.testing.assert_allclose(out["C_t"], np.broadcast_to([0, 0, config.height_prior], (B, 3)))
  np.testing.assert_allclose(out["C_r"], np.broadcast_to(geometry.CAMERA_TO_SATELLITE_AXES, (B, 3, 3)))
  assert out["f_ground"].shape == (B, N, H, W, config.align_dim)
  assert out["f_sat"].shape == (B, S, S, config.align_dim)
  assert out["points_sat"].shape == (B, N, H, W, 3) and out["metric_camera_poses"].shape == (B, N, 4, 4)


def test_views_permuted(model):
  """Full permutations of the views permute the per-view outputs and leave beta, C unchanged.

  beta and C come from satellite tokens attending to the *set* of all ground tokens (no view
  embedding), and Pi3 is view-equivariant, so they are invariant under every permutation; dX, X',
  conf, f_G are equivariant. T' and points_sat are relative to the first view, so they permute
  only when view 1 stays first; otherwise the relative poses change to the new reference.
  """
  config, params, forward = model
  params = perturb_heads(params)
  x, s = inputs()
  x, s = x[:1], jnp.broadcast_to(s[:1], (B, S, S, 3))
  perm_all, perm_tail = np.array([2, 0, 1]), np.array([0, 2, 1])
  changed = x.at[:, 1].set(1 - x[:, 1])
  out = forward(params, jnp.concatenate([x, x[:, perm_all], x[:, perm_tail], changed]), s)
  o = jax.tree.map(np.asarray, out)

  for name in ("beta", "C_r", "C_t"):
    for row in (1, 2):
      np.testing.assert_allclose(o[name][row], o[name][0], rtol=1e-5, atol=1e-5, err_msg=name)
  for name in ("delta_points", "metric_local_points", "conf", "f_ground"):
    for row, perm in ((1, perm_all), (2, perm_tail)):
      np.testing.assert_allclose(o[name][row], o[name][0][perm], rtol=1e-4, atol=1e-4, err_msg=name)
  for name in ("metric_camera_poses", "points_sat"):
    np.testing.assert_allclose(o[name][2], o[name][0][perm_tail], rtol=1e-4, atol=2e-4, err_msg=name)
  rel = o["relative_poses"][0]
  np.testing.assert_allclose(o["relative_poses"][1],
                             np.linalg.inv(rel[perm_all[0]]) @ rel[perm_all], atol=1e-4)
  # Not trivially so: the views interact, and the heads see them.
  assert np.abs(o["beta"][3] - o["beta"][0]) > 1e-4 * o["beta"][0]
  assert np.abs(o["delta_points"][3, 0] - o["delta_points"][0, 0]).max() > 1e-3
  assert np.abs(o["delta_points"][0]).max() > 1e-3


def test_gradients_reach_heads_fusion_and_satellite_clone(model, grad_fn):
  config, params, _ = model
  trainable, frozen = satmetric.split_trainable(perturb_heads(params, seed=1))
  images, satellite = inputs(seed=2)
  weights = jax.random.normal(jax.random.key(6), (B, N, H, W, 3))
  loss, grads = grad_fn(trainable, frozen, images, satellite, weights)
  assert np.isfinite(loss)
  norm = lambda tree: float(optax.tree.norm(tree))
  for name in ("beta_head", "offset_head", "correction_head", "fusion"):
    assert norm(grads[name]) > 0, name
  for path in (("beta_head", "proj"), ("offset_head", "out"), ("correction_head", "proj"),
               ("fusion", "sat_proj"), ("fusion", "ground_proj"),
               ("satellite", "encoder", "patch_embed"), ("satellite", "decoder_3")):
    node = grads
    for key in path:
      node = node[key]
    assert norm(node) > 0, path
  assert all(np.isfinite(x).all() for x in jax.tree.leaves(grads))
