"""satjax.objective: targets from depth and intrinsics, (sum, count) terms, masks, validity."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax import geometry, losses, objective, static_config
from satjax.data import geo
from satjax.models import satmetric

close = np.testing.assert_allclose
B, N, H, W = 2, 3, 4, 6
CFG = objective.ObjectiveConfig(meters_per_pixel=0.5)


@dataclasses.dataclass(frozen=True)
class _Model:
  """The two SatMetricConfig fields `loss` reads."""
  pose_composition: str = "similarity"
  use_satellite: bool = True


def _toy(seed: int = 0):
  """A batch and predictions that fit it: Pi3 points are the truth divided by a per-sample scale."""
  rng = np.random.default_rng(seed)
  K = np.array([[5.0, 0, 3.1], [0, 5.0, 1.9], [0, 0, 1]], np.float32)
  depth = rng.uniform(2.0, 9.0, (B, N, H, W)).astype(np.float32)
  depth[0, 1, :2] = 0.0  # some invalid pixels
  poses = np.stack([[geo.level_camera_to_world(rng.uniform(-5, 5, 2), 1.6, rng.uniform(-3, 3))
                     for _ in range(N)] for _ in range(B)]).astype(np.float32)
  batch = {
      "depth": jnp.asarray(depth), "intrinsics": jnp.asarray(np.broadcast_to(K, (B, N, 3, 3))),
      "cam_to_world": jnp.asarray(poses), "view_mask": jnp.ones((B, N), bool),
      "sample_mask": jnp.ones((B,), bool),
      "gps_true": jnp.asarray(np.stack([[p[0, 0, 3], p[0, 1, 3], 0.0] for p in poses]), jnp.float32),
  }
  tgt = objective.targets(batch)
  scale = jnp.array([2.0, 0.5])
  rel = tgt["gt_relative_poses"]
  pred = {
      "local_points": tgt["gt_local_points"] / scale[:, None, None, None, None],
      "relative_poses": rel.at[..., :3, 3].divide(scale[:, None, None]),
      "beta": jnp.array([1.5, 0.6]),
      "C_r": tgt["gt_poses"][:, 0, :3, :3], "C_t": tgt["gt_poses"][:, 0, :3, 3],
      "delta_points": jnp.zeros((B, N, H, W, 3)),
  }
  return batch, tgt, pred


def test_targets_are_the_depth_backprojected_at_pixel_centres():
  batch, tgt, _ = _toy()
  pts = np.asarray(tgt["gt_local_points"])
  K = np.asarray(batch["intrinsics"][0, 0], np.float64)
  uvw = pts @ K.T  # project back
  valid = np.asarray(tgt["point_mask"])
  u = uvw[..., 0] / np.where(valid, uvw[..., 2], 1)
  v = uvw[..., 1] / np.where(valid, uvw[..., 2], 1)
  cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
  close(u[valid], np.broadcast_to(cols, u.shape)[valid], atol=1e-4)
  close(v[valid], np.broadcast_to(rows, v.shape)[valid], atol=1e-4)
  close(pts[..., 2][valid], np.asarray(batch["depth"])[valid], rtol=1e-6)
  assert not valid[0, 1, :2].any() and valid[0, 1, 2:].all()
  # Padded views and padded samples hold no valid pixel.
  masked = objective.targets({**batch, "view_mask": batch["view_mask"].at[1, 2].set(False),
                              "sample_mask": jnp.array([False, True])})
  assert not np.asarray(masked["point_mask"])[0].any()
  assert not np.asarray(masked["point_mask"])[1, 2].any()
  assert np.asarray(masked["view_mask"]).tolist() == [[False] * 3, [True, True, False]]


def test_perfect_pose_and_scale_give_zero_terms():
  _, tgt, pred = _toy()
  total, terms = objective.loss(_Model(), CFG, {**pred, "beta": jnp.array([2.0, 0.5])}, tgt)
  means = objective.mean_terms(terms)
  close(means["beta_hat"], 1.25, rtol=1e-5)  # the mean of the two scales
  for key in ("scale", "rot", "trans", "points"):
    assert means[key] < 1e-5, (key, means[key])
  assert float(total) < 1e-4


def test_terms_are_sum_count_pairs_that_aggregate_over_batches():
  _, tgt, pred = _toy()
  pred = {**pred, "C_t": pred["C_t"] + jnp.array([[3.0, -1.0, 0.5], [0.2, 0.4, 0.0]])}
  _, whole = objective.loss(_Model(), CFG, pred, tgt)
  halves = [objective.loss(_Model(), CFG, jax.tree.map(lambda a: a[i:i + 1], pred),
                           jax.tree.map(lambda a: a[i:i + 1], tgt))[1] for i in range(B)]
  for key, (s, c) in whole.items():
    close(float(s), sum(float(h[key][0]) for h in halves), rtol=1e-5, err_msg=key)
    close(float(c), sum(float(h[key][1]) for h in halves), err_msg=key)
  assert float(whole["rot"][1]) == B * N and float(whole["scale"][1]) == B


def test_weights_scale_the_total():
  _, tgt, pred = _toy()
  pred = {**pred, "C_t": pred["C_t"] + 1.0}
  cfg = dataclasses.replace(CFG, weights=objective.LossWeights(scale=2.0, rot=0.5, trans=0.0,
                                                                 triplet=1.0, points=3.0))
  total, terms = objective.loss(_Model(), cfg, pred, tgt)
  m = objective.mean_terms(terms)
  close(float(total), 2.0 * m["scale"] + 0.5 * m["rot"] + 3.0 * m["points"], rtol=1e-5)


def test_a_sample_without_depth_adds_no_scale_term():
  # Oxford, or KITTI with depth='none': beta_hat is unknown, so no scale target (today ~1e8).
  batch, _, pred = _toy()
  tgt = objective.targets({**batch, "depth": batch["depth"].at[1].set(0.0)})
  total, terms = objective.loss(_Model(), CFG, pred, tgt)
  assert float(terms["scale"][1]) == 1 and float(terms["beta_hat"][1]) == 1
  assert np.isfinite(float(total)) and float(total) < 10
  # Its first view still has a translation term (T = I), its other views do not (they need beta_hat).
  assert float(terms["trans"][1]) == B * N - (N - 1)
  assert float(terms["points"][1]) == float(tgt["point_mask"][0].sum())


def test_padded_views_and_samples_change_nothing():
  batch, tgt, pred = _toy()
  pred = {**pred, "C_t": pred["C_t"] + 1.5, "beta": jnp.array([1.0, 0.9])}
  per_view = ("local_points", "relative_poses", "delta_points")
  two = {k: (v[:, :2] if k in per_view else v) for k, v in pred.items()}
  two_views = {k: (v[:, :2] if k in ("depth", "intrinsics", "cam_to_world", "view_mask") else v)
               for k, v in batch.items()}
  want_total, want = objective.loss(_Model(), CFG, two, objective.targets(two_views))
  # The third view padded: garbage predictions there (NaN included) must not reach any term.
  nan_view = lambda a: a.at[:, 2].set(jnp.nan)
  garbage = {**pred, "local_points": nan_view(pred["local_points"]),
             "relative_poses": nan_view(pred["relative_poses"]),
             "delta_points": nan_view(pred["delta_points"])}
  padded = objective.targets({**batch, "view_mask": batch["view_mask"].at[:, 2].set(False)})
  got_total, got = objective.loss(_Model(), CFG, garbage, padded)
  close(float(got_total), float(want_total), rtol=1e-5)
  for key in want:
    close(np.asarray(got[key]), np.asarray(want[key]), rtol=1e-5, err_msg=key)
  # Nor any gradient: every one finite, the real views' those of the two-view batch.
  grad = lambda p, t: jax.grad(lambda q: objective.loss(_Model(), CFG, q, t)[0])(p)
  want_grad, got_grad = grad(two, objective.targets(two_views)), grad(garbage, padded)
  for key, g in got_grad.items():
    assert np.isfinite(np.asarray(g)).all(), key
    g = g[:, :2] if key in per_view else g
    close(np.asarray(g), np.asarray(want_grad[key]), rtol=1e-5, atol=1e-7, err_msg=key)
  # A padded sample (sample_mask False) counts zero times.
  _, one = objective.loss(_Model(), CFG, jax.tree.map(lambda a: a[:1], pred),
                          jax.tree.map(lambda a: a[:1], tgt))
  _, pad = objective.loss(_Model(), CFG, pred, objective.targets(
      {**batch, "sample_mask": jnp.array([True, False])}))
  for key in one:
    close(np.asarray(pad[key]), np.asarray(one[key]), rtol=1e-5, err_msg=key)


def test_pose_composition_switches_the_translation_term():
  _, tgt, pred = _toy()
  pred = {**pred, "C_r": geometry.yaw_rotation(jnp.array([0.3, -0.2])) @ pred["C_r"]}
  bh = jax.vmap(losses.beta_hat)(pred["local_points"], tgt["gt_local_points"], None,
                                 tgt["point_mask"])
  T = pred["relative_poses"]
  for composition, c_r in (("similarity", pred["C_r"]), ("paper", None)):
    _, terms = objective.loss(_Model(pose_composition=composition), CFG, pred, tgt)
    want = losses.translation_loss(T[..., :3, 3], pred["C_t"], bh, tgt["gt_poses"][..., :3, 3],
                                   CFG.huber_delta, c_r)
    close(float(terms["trans"][0]), float(want.sum()), rtol=1e-5, err_msg=composition)


def test_triplet_positive_validity_and_value():
  _, tgt, pred = _toy()
  S, cfg = 24, dataclasses.replace(CFG, search_radius_m=3.0)  # map 13 cells: +-3 m
  _, search = objective.bev_search(cfg, S)
  # A distance map with its minimum at the true cell of sample 0; sample 1 far outside the map.
  gps = jnp.array([[2.0, -1.5, 0.0], [10.0, 0.0, 0.0]])
  cell, inside = objective.triplet_positive(cfg, S, gps)
  assert inside.tolist() == [True, False]
  close(np.asarray(search.cell_to_translation(cell[:1].astype(jnp.float32))), [[2.0, -1.5]],
        atol=cfg.meters_per_pixel / 2)
  corr = jnp.full((B, search.map_size, search.map_size), 2.0).at[0, cell[0, 0], cell[0, 1]].set(0.0)
  _, terms = objective.loss(_Model(), cfg, {**pred, "corr": corr, "f_sat": jnp.zeros((B, S, S, 1))},
                            {**tgt, "gps_true": gps})
  want = losses.triplet_loss(corr, cell)[0]
  close(float(terms["triplet"][0]), float(want), rtol=1e-6)
  assert float(terms["triplet"][1]) == 1


def test_gradients_are_finite_and_none_flows_through_beta_hat():
  _, tgt, pred = _toy()
  pred = {**pred, "C_t": pred["C_t"] + 0.7, "delta_points": pred["delta_points"] + 0.01}
  grads = jax.grad(lambda p: objective.loss(_Model(), CFG, p, tgt)[0])(pred)
  for key, g in grads.items():
    assert np.all(np.isfinite(np.asarray(g))), key
  for key in ("beta", "C_r", "C_t", "delta_points"):
    assert float(jnp.abs(grads[key]).max()) > 0, key
  # local_points only reach the loss through the points term (beta_hat is a stopped target).
  no_points = dataclasses.replace(CFG, weights=objective.LossWeights(points=0.0))
  g = jax.grad(lambda x: objective.loss(_Model(), no_points, {**pred, "local_points": x}, tgt)[0])(
      pred["local_points"])
  assert float(jnp.abs(g).max()) == 0


def test_baseline_terms_share_the_weights():
  _, tgt, pred = _toy()
  base = {"beta": jnp.array([1.0, 1.0]), "C_r": pred["C_r"], "C_t": pred["C_t"] + 2.0}
  total0, _ = objective.loss(_Model(), CFG, pred, tgt)
  total, terms = objective.loss(_Model(), CFG, {**pred, "baseline": base}, tgt)
  m = objective.mean_terms(terms)
  assert set(objective.BASELINE_TERMS) <= set(terms)
  close(float(total - total0), m["baseline_scale"] + m["baseline_rot"] + m["baseline_trans"],
        rtol=1e-5)


def test_default_config_round_trips_and_rejects_typos():
  cfg = objective.default_config()
  assert static_config.to_dataclass(objective.ObjectiveConfig, cfg) == objective.ObjectiveConfig()
  cfg.weights.triplet = 0.25
  assert static_config.to_dataclass(objective.ObjectiveConfig, cfg).weights.triplet == 0.25
  with pytest.raises(KeyError, match="tripplet"):
    static_config.to_dataclass(objective.ObjectiveConfig, {"weights": {"tripplet": 1.0}})


def test_search_covers_the_noise_square_in_any_rotation():
  # The corners of the +-20 m forward/left noise square, turned by any heading, stay in the map.
  _, search = objective.bev_search(objective.ObjectiveConfig(meters_per_pixel=0.8), 128)
  corners = np.array([[20.0, 20.0], [20.0, -20.0], [-20.0, 20.0], [-20.0, -20.0]])
  for angle in np.linspace(-math.pi, math.pi, 73):
    c, s = math.cos(angle), math.sin(angle)
    t = corners @ np.array([[c, s], [-s, c]])
    cell = np.round(np.asarray(search.translation_to_cell(jnp.asarray(t))))
    assert np.all((cell >= 0) & (cell <= search.map_size - 1)), angle


def test_localisation_searches_reject_empty_ranges():
  # The heading and scale searches name the setting that is out of range.
  for bad, match in ((dict(yaw_search_steps=0), "yaw_search_steps"),
                     (dict(scale_search_steps=0), "scale_search_steps"),
                     (dict(scale_search=1.0), "scale_search")):
    config = objective.ObjectiveConfig(**bad)
    search = objective.yaw_offsets if "yaw" in match else objective.scale_factors
    with pytest.raises(ValueError, match=match):
      search(config)
  np.testing.assert_allclose(objective.scale_factors(objective.ObjectiveConfig()),
                             np.linspace(0.85, 1.15, 7), atol=1e-6)


def test_a_padded_views_garbage_leaves_no_nan_in_the_triplets_gradients(monkeypatch):
  # The BEV of predict splats T' X' of every view; a padded view weighs 0 there, but its Pi3
  # outputs composed with beta and C before the splat dropped them, so a NaN among them made
  # beta's, C_r's and dX's gradients NaN (0 * NaN). They must be those of finite garbage.
  batch, tgt, pred = _toy()
  S, cfg = 24, dataclasses.replace(CFG, search_radius_m=3.0)
  rng = np.random.default_rng(1)
  f_ground = jnp.asarray(rng.normal(size=(B, N, H, W, 4)), jnp.float32)
  f_sat = jnp.asarray(rng.normal(size=(B, S, S, 4)), jnp.float32)
  vm = batch["view_mask"].at[:, 2].set(False)
  batch = {**batch, "view_mask": vm, "images": jnp.zeros((B, N, H, W, 3)),
           "satellite": jnp.zeros((B, S, S, 3)), "gps_noisy": jnp.zeros((B, 3))}
  tgt = objective.targets(batch)

  def total(p, garbage):
    fake = {k: v.at[:, 2].set(garbage) for k, v in pred.items()
            if k in ("local_points", "relative_poses")}
    def forward(config, params, images, satellite, prior, view_mask=None):
      metric = satmetric.compose_metric(fake["local_points"], fake["relative_poses"], p["dx"],
                                        p["beta"], p["C_r"], p["C_t"])
      return {**pred, **fake, **p, **metric, "delta_points": p["dx"],
              "conf": jnp.zeros((B, N, H, W, 1)), "f_ground": f_ground, "f_sat": f_sat}
    monkeypatch.setattr(satmetric, "forward", forward)
    out = objective.predict(_Model(), cfg, None, batch)
    weights = objective.LossWeights(scale=0, rot=0, trans=0, triplet=1, points=0)
    return objective.loss(_Model(), dataclasses.replace(cfg, weights=weights), out, tgt)[0]

  p = {k: pred[k] for k in ("beta", "C_r", "C_t")}
  p = {**p, "dx": pred["delta_points"].at[:, 2].set(jnp.nan) + 0.01}
  want, got = (jax.grad(total)(p, garbage) for garbage in (3.0, jnp.nan))
  for key in ("beta", "C_r", "dx"):
    g = np.asarray(got[key])[:, :2] if key == "dx" else np.asarray(got[key])
    w = np.asarray(want[key])[:, :2] if key == "dx" else np.asarray(want[key])
    assert np.isfinite(g).all(), key
    close(g, w, rtol=1e-5, atol=1e-7, err_msg=key)
  assert float(jnp.abs(want["beta"]).max()) > 0
