"""satjax.evaluate and eval.py: every protocol's numbers against an independent computation on a
hand-made batch, padding, the correlation confidence, tables and files, prediction files, eval.py
on a trained smoke run, and every protocol on the dataset fixtures.

Cheap by construction: the protocols run on hand-made predictions (host numpy, no model); the
model runs in one jitted predict per data shape (evaluate.make_predict is cached), shared by the
fixture sources and the trained run, which all use the smoke config's shapes.
"""

import json
import math
import os
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from satjax import checkpoint, evaluate, hosts, metrics, objective, sharding, trainer
from satjax.data import geo, pipeline, sources as data_sources

REPO = pathlib.Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "synthetic.py") + ":smoke"
SOURCE = "test_cross_area"  # the smoke config's eval source

B, N, H, W = 3, 3, 8, 8  # the hand-made batch: sample 2 and view (0, 2) are padding
S0 = 2.0  # Pi3 units of the hand-made points: metres / S0, so beta_hat = S0


def smoke_config():
  from configs import synthetic
  c = synthetic.get_config("smoke")
  c.eval.protocols = ()
  c.mesh_shape = (1, 1)
  return c


def hand_config(**eval_overrides):
  c = smoke_config()
  c.data.image_size, c.data.num_views = (H, W), N
  c.eval.max_depth = 9.0  # the hand-made depth reaches 10 m: the cap must drop some pixels
  c.eval.pointcloud_max_points = 0
  c.eval.update(eval_overrides)
  return c


# --------------------------------------------------------------------------------------------------
# A hand-made batch and predictions with known answers


def offset(pose, along, left, dyaw_deg=0.0):
  """(B, 3) poses moved `along` metres along their heading, `left` to its left, yaw turned."""
  x, y, yaw = (np.asarray(pose, np.float64)[..., k] for k in range(3))
  c, s = np.cos(yaw), np.sin(yaw)
  return np.stack([x + along * c - left * s, y + along * s + left * c,
                   yaw + np.radians(dyaw_deg)], -1)


def hand_batch(seed=0):
  """(batch, dense depth): the GT depth is the dense one with holes; the padded view keeps GT
  depth (only view_mask says it is padding) and the padded sample is a sample of its own."""
  rng = np.random.default_rng(seed)
  K = np.array([[6.0, 0, W / 2], [0, 6.0, H / 2], [0, 0, 1]])
  dense = rng.uniform(2.0, 10.0, (B, N, H, W))
  depth = np.where(rng.random((B, N, H, W)) < 0.2, 0.0, dense)
  poses = np.zeros((B, N, 4, 4))
  for b in range(B):
    x, y, yaw = rng.uniform(-10, 10, 2).tolist() + [rng.uniform(-np.pi, np.pi)]
    for i in range(N):  # each view 2 m further along the heading, turned a little
      xy = (x + 2 * i * np.cos(yaw), y + 2 * i * np.sin(yaw))
      poses[b, i] = geo.level_camera_to_world(xy, 1.6, yaw + 0.1 * i)
  view_mask = np.ones((B, N), bool)
  view_mask[0, 2] = False
  true = geo.ground_pose(poses[:, 0])
  f32 = lambda a: np.asarray(a, np.float32)
  prior = np.concatenate([offset(true[:1], 6, 8, 4), offset(true[1:], 0, -2, -1)])
  batch = {"depth": f32(depth), "intrinsics": f32(np.broadcast_to(K, (B, N, 3, 3))),
           "cam_to_world": f32(poses), "view_mask": view_mask,
           "sample_mask": np.array([True, True, False]), "gps_true": f32(true),
           "gps_noisy": f32(prior),
           "satellite": np.zeros((B, 32, 32, 3), np.float32), "index": np.array([0, 1, 1]),
           "source_id": np.zeros(B, np.int32)}
  return batch, dense


def corr_maps(config, peaks):
  """(len(peaks), M, M) distance maps of the config's search: d = 4 but 0 at the given cells
  (a list of (row, col) per map; an empty list gives a flat map, d = 2)."""
  _, search = objective.bev_search(evaluate._objective_config(config), 32)
  M = search.map_size
  maps = np.full((len(peaks), M, M), 4.0)
  for k, cells in enumerate(peaks):
    if not cells:
      maps[k] = 2.0
    for r, c in cells:
      maps[k, r, c] = 0.0
  return maps, search


def hand_pred(config, batch, dense, beta=S0, dx=0.0, rigid=np.eye(4), garbage=50.0):
  """Everything make_predict returns, for a model whose Pi3 points are the dense depth / S0,
  corrected by dx * X, scaled by beta and placed by `rigid` after the true camera 0 (so with
  beta = S0 and dx = 0 the satellite-frame points are the GT moved by `rigid`). The padded
  sample and the padded view get points `garbage` times too far: they must count nowhere."""
  tgt = jax.tree.map(np.asarray, objective.targets(
      {k: jnp.asarray(v) for k, v in batch.items() if k != "satellite"}))
  rays = np.asarray(objective.pixel_rays(jnp.asarray(batch["intrinsics"]), H, W), np.float64)
  X = rays * dense[..., None] / S0  # (B, N, H, W, 3)
  X[0, 2] *= garbage
  X[2] *= garbage
  dX = dx * X
  betas = np.array([beta, beta, 100.0])
  C = batch["cam_to_world"].astype(np.float64)
  rel = np.linalg.inv(C[:, :1]) @ C  # camera i -> camera 0, metres
  rel[..., :3, 3] /= S0  # Pi3 units
  metric_rel = rel.copy()
  metric_rel[..., :3, 3] *= betas[:, None, None]
  T = rigid @ C[:, :1] @ metric_rel  # (B, N, 4, 4) camera i -> satellite frame
  local = betas[:, None, None, None, None] * (X + dX)
  points_sat = np.einsum("bnij,bnhwj->bnhwi", T[..., :3, :3], local) + T[:, :, None, None, :3, 3]
  true = batch["gps_true"]
  pose = np.concatenate([offset(true[:1], 2, 4.5, 2), offset(true[1:2], -1.5, 0, -0.5),
                         offset(true[2:], 1000, 0)])
  corr, _ = corr_maps(config, [[(5, 7)], [], [(3, 3)]])
  world = np.einsum("bnij,bnhwj->bnhwi", C[..., :3, :3], rays * dense[..., None]) + C[
      :, :, None, None, :3, 3]
  return {"local_points": X, "delta_points": dX, "beta": betas, "beta_hat": np.full(B, S0),
          "C_r": T[:, 0, :3, :3], "C_t": T[:, 0, :3, 3], "relative_poses": rel,
          "metric_camera_poses": T, "points_sat": points_sat, "pose": pose,
          "gt_local_points": tgt["gt_local_points"], "point_mask": tgt["point_mask"],
          "view_mask": tgt["view_mask"], "corr": corr,
          "position_corr": np.concatenate([offset(true[:1], 0, 0.5), offset(true[1:2], 6, 0),
                                           offset(true[2:], 0, 500)])[:, :2],
          "yaw_corr": true[:, 2] + np.radians([1.0, -3.0, 0.0]),  # the correlation's heading
          "scale_corr": np.array([1.05 * S0, 1.05 * S0, 100.0]),  # and its beta: 5 % too large
          "baseline": {"beta": np.array([3.0, 3.0, 1e4]), "points_sat": 1.3 * world,
                       "pose": offset(true, 7, 0)}}


def run_protocol(name, config, batches, extra=None):
  protocol = evaluate.PROTOCOLS[name](config, extra or {})
  for batch, pred in batches:
    protocol.update(batch, pred)
  return protocol.result()


# --------------------------------------------------------------------------------------------------
# Depth


DELTAS = {"delta_1.25": 1.25, "delta_1.25^2": 1.25 ** 2, "delta_1.25^3": 1.25 ** 3}


def expected_depth(pred, gt, valid):
  """Pi3's dataset value of each metric, by hand: per unit (axis 0) means over its valid
  pixels, then the mean over units weighted by their valid pixels."""
  per, counts = [], []
  for p, g, v in zip(pred, gt, valid):
    p, g = p[v], g[v]
    ratio = np.maximum(p / g, g / p)
    per.append({"abs_rel": np.mean(np.abs(p - g) / g), "sq_rel": np.mean((p - g) ** 2 / g),
                "rmse": np.sqrt(np.mean((p - g) ** 2)),
                "log_rmse": np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2)),
                **{k: np.mean(ratio < t) for k, t in DELTAS.items()}})
    counts.append(v.sum())
  return {k: np.average([u[k] for u in per], weights=counts) for k in per[0]}


def check_depth_rows(got, want_depth, gt, valid):
  for row, depth in want_depth.items():
    want = expected_depth(depth, gt, valid)
    for k, v in want.items():
      np.testing.assert_allclose(got[row][k], v, rtol=2e-5, atol=1e-6, err_msg=f"{row} {k}")


def test_video_depth_rows_against_a_hand_computation():
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, beta=1.2 * S0)  # every metric prediction 1.2 x GT
  got = run_protocol("video_depth", config, [(batch, pred)])
  assert set(got) == {"Ours", "Ours, the correlation's β", "Ours, GT scale", "Pi3, GT scale",
                      "w/o Sat", "scale error"}
  np.testing.assert_allclose(got["Ours"]["abs_rel"], 0.2, rtol=1e-5)
  np.testing.assert_allclose(got["Ours"]["log_rmse"], np.log(1.2), rtol=1e-5)
  assert got["Ours"]["delta_1.25"] == 1.0
  for row in ("Ours, GT scale", "Pi3, GT scale"):
    assert got[row]["abs_rel"] < 1e-6 and got[row]["rmse"] < 1e-5, row
  np.testing.assert_allclose(got["w/o Sat"]["abs_rel"], 3.0 / S0 - 1, rtol=1e-5)
  np.testing.assert_allclose(got["scale error"]["Ours"], 0.2, rtol=1e-6)
  np.testing.assert_allclose(got["scale error"]["w/o Sat"], 0.5, rtol=1e-6)
  np.testing.assert_allclose(got["scale error"]["Ours, the correlation's β"], 0.05, rtol=1e-5)
  # Every column by hand: the two real samples, their real views, 0 < gt < max_depth.
  gt = batch["depth"][:2].reshape(2, -1)
  valid = ((gt > 0) & (gt < config.eval.max_depth)
           & np.repeat(batch["view_mask"][:2], H * W, axis=1))
  check_depth_rows(got, {"Ours": 1.2 * dense[:2].reshape(2, -1),
                         "Ours, the correlation's β": 1.05 * dense[:2].reshape(2, -1),
                         "w/o Sat": 1.5 * dense[:2].reshape(2, -1)}, gt, valid)


def test_the_gt_scale_is_fitted_on_the_pixels_the_depth_columns_score():
  rng = np.random.default_rng(0)
  gt = rng.uniform(-20.0, 20.0, (1, 2, 6, 8, 3))
  gt[..., 2] = rng.uniform(2.0, 160.0, gt.shape[:-1])  # about half beyond the 80 m cap
  far = gt[..., 2] >= 80.0
  X = gt / 2.0
  X[far] /= 1.5  # a base that squashes the far field the table leaves out
  mask = np.ones(gt.shape[:-1], bool)
  mask[0, 1, :2] = False  # a hole (or a padded view) stays out either way
  X[0, 1, :2] = 1e3
  np.testing.assert_allclose(evaluate.gt_scale(X, gt, mask, 80.0), [2.0], rtol=1e-6)
  np.testing.assert_allclose(evaluate.gt_scale(X, gt, mask, None), [3.0], rtol=1e-6)  # the far


def test_mono_depth_reads_view_0_and_separates_the_correction_from_the_scale():
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, beta=2.4, dx=0.05)  # beta (X + dX) = 1.26 x GT
  for key in ("local_points", "delta_points"):  # the other views are none of mono's business
    pred[key][:, 1:] *= 50
  got = run_protocol("mono_depth", config, [(batch, pred)])
  np.testing.assert_allclose(got["Ours"]["abs_rel"], 0.26, rtol=1e-5)
  assert got["Ours, GT scale"]["abs_rel"] < 1e-6  # X + dX at its own scale: dX's 5 % go too
  assert got["Pi3, GT scale"]["abs_rel"] < 1e-6
  gt = batch["depth"][:2, 0].reshape(2, -1)
  valid = (gt > 0) & (gt < config.eval.max_depth)
  view0 = dense[:2, 0].reshape(2, -1)
  check_depth_rows(got, {"Ours": 1.26 * view0, "w/o Sat": 1.5 * view0}, gt, valid)


def test_the_gt_scale_rows_fit_the_depth_per_frame_or_per_sequence_as_pi3_does():
  # A base whose view 1 comes 1.5x too deep: mono's fit, one scale per frame, takes it out;
  # video's, one per sequence, cannot. The fit is Pi3's (IRLS towards the L1 scale of the depth,
  # metrics.depth_metrics' "irls_scale"), whatever scale the row's depth comes in.
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense)
  pred["local_points"][:, 1] *= 1.5
  mono = run_protocol("mono_depth", config, [(batch, pred)])
  video = run_protocol("video_depth", config, [(batch, pred)])
  assert mono["Pi3, GT scale"]["abs_rel"] < 1e-6
  assert video["Pi3, GT scale"]["abs_rel"] > 0.05
  view_mask = batch["view_mask"][:2, :, None, None]
  gt, z = (np.where(view_mask, x[:2], 0) for x in (batch["depth"], pred["local_points"][..., 2]))
  scale = np.asarray(metrics.depth_metrics(z, gt, "irls_scale", max_depth=config.eval.max_depth,
                                           pooled_ndim=3)["scale"])  # (2,) one per sequence
  assert np.all((S0 / 1.5 < scale) & (scale < S0)), scale
  valid = (gt > 0) & (gt < config.eval.max_depth)
  check_depth_rows(video, {"Pi3, GT scale": (scale[:, None, None, None] * z).reshape(2, -1)},
                   gt.reshape(2, -1), valid.reshape(2, -1))
  pred["local_points"] *= 7.0  # the row's own scale is fitted away
  again = run_protocol("video_depth", config, [(batch, pred)])
  np.testing.assert_allclose(again["Pi3, GT scale"]["abs_rel"], video["Pi3, GT scale"]["abs_rel"],
                             rtol=1e-5)


# --------------------------------------------------------------------------------------------------
# Point clouds


def rigid_motion(yaw_deg=25.0, t=(1.5, -2.0, 0.3)):
  m = np.eye(4)
  c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
  m[:2, :2] = [[c, -s], [s, c]]
  m[:3, 3] = t
  return m


def gt_clouds(batch, dense):
  """[(P, 3)] the valid GT points of each real sample, in the satellite frame, by hand."""
  K = batch["intrinsics"][0, 0].astype(np.float64)
  u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
  rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3)
  out = []
  for b in range(2):
    pts = []
    for i in range(N):
      ok = (batch["depth"][b, i] > 0) & batch["view_mask"][b, i]
      cam = rays[ok] * batch["depth"][b, i][ok][:, None]
      C = batch["cam_to_world"][b, i].astype(np.float64)
      pts.append(cam @ C[:3, :3].T + C[:3, 3])
    out.append(np.concatenate(pts))
  return out


def nearest(a, b):
  """Distance from each point of a to its nearest point of b, brute force."""
  return np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1)


def test_pointcloud_rigidly_moved_gt_is_perfect_and_a_scaled_one_shows_only_in_pred_rows(
    tmp_path):
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, rigid=rigid_motion())
  got = run_protocol("pointcloud", config, [(batch, pred)])
  assert set(got) == {"Ours", "Ours, GT scale", "Pi3, GT scale"}
  for row, v in got.items():
    assert v["acc_mean"] < 1e-4 and v["comp_median"] < 1e-4 and v["nc_mean"] > 0.999, (row, v)
  # Another method's points (in a frame of its own): rigidly aligned as Ours, and by Sim(3) in
  # its GT-scale row. The GT moved and 1.5 times too large: the Pred row shows the scale.
  points = 1.5 * pred["points_sat"][:2]
  path = write_predictions(tmp_path / "pts.npz", source=np.array([SOURCE] * 2),
                           index=np.array([0, 1]), points=points)
  files = hand_config(baselines={"Cloud": path})
  extra = evaluate._predictions_for(evaluate.load_prediction_files(files), files, SOURCE, 2)
  with_file = run_protocol("pointcloud", files, [(batch, pred)], extra)
  assert with_file["Cloud (GT scale)"]["acc_mean"] < 1e-4, with_file["Cloud (GT scale)"]
  assert with_file["Cloud (Pred)"]["acc_mean"] > 0.1 and with_file["Ours"] == got["Ours"]
  assert "Cloud (Pred)" not in run_protocol("ablation", files, [(batch, pred)], extra)

  # 1.5 x the (moved) cloud: a metric scale error. Without ICP the rigid alignment only moves the
  # centroid (a scaling does not change the best rotation), so Acc / Comp follow by hand.
  config = hand_config(icp_threshold=None)
  pred["points_sat"] = 1.5 * pred["points_sat"]
  got = run_protocol("pointcloud", config, [(batch, pred)])
  acc, comp = [], []
  for gt in gt_clouds(batch, dense):
    aligned = 1.5 * (gt - gt.mean(0)) + gt.mean(0)
    acc.append(nearest(aligned, gt))
    comp.append(nearest(gt, aligned))
  np.testing.assert_allclose(got["Ours"]["acc_mean"], np.mean([a.mean() for a in acc]), rtol=1e-5)
  np.testing.assert_allclose(got["Ours"]["comp_median"], np.mean([np.median(c) for c in comp]),
                             rtol=1e-5)
  assert got["Ours"]["acc_mean"] > 0.3
  assert got["Ours, GT scale"]["acc_mean"] < 1e-4  # Sim(3) takes the scale out


def test_ablation_rows_drop_the_satellite_and_the_correction():
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, dx=0.05, rigid=rigid_motion())
  got = run_protocol("ablation", config, [(batch, pred)])
  assert list(got) == ["w/o Sat", "w/o Correction", "Ours"]
  assert got["w/o Correction"]["acc_mean"] < 1e-4  # T' beta X: the moved GT
  assert got["Ours"]["acc_mean"] > 1e-2  # T' beta (X + 0.05 X): each view stretched by 5 %
  assert got["w/o Sat"]["acc_mean"] > 1e-2  # the baseline's points are 1.3 x the GT


def test_pointcloud_and_ablation_on_one_batch_measure_ours_once_and_score_as_alone(monkeypatch):
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, dx=0.05, rigid=rigid_motion())
  alone = {name: run_protocol(name, config, [(batch, dict(pred))])
           for name in ("pointcloud", "ablation")}
  normals = []  # one per cloud measured: a scene's ground truth, then a row's prediction
  real = metrics.estimate_normals
  monkeypatch.setattr(metrics, "estimate_normals", lambda *a: (normals.append(1), real(*a))[1])
  runs = {name: evaluate.PROTOCOLS[name](config, {}) for name in alone}
  evaluate.update_runs(runs, batch, {False: pred})
  assert {name: run.result() for name, run in runs.items()} == alone
  assert evaluate.SCENE_MEMOS not in pred
  scenes = int(np.asarray(batch["sample_mask"]).sum())
  # The ground truth, Ours, Ours GT scale, Pi3 GT scale, then w/o Sat and w/o Correction (alone:
  # the ground truth and three rows each).
  assert len(normals) == 6 * scenes


# --------------------------------------------------------------------------------------------------
# Localisation


def test_localization_rows_split_errors_along_and_across_the_true_heading():
  config = hand_config()
  batch, dense = hand_batch()
  got = run_protocol("localization", config, [(batch, hand_pred(config, batch, dense))])
  # Regression C: sample 0 2 m along, 4.5 m left, 2 deg; sample 1 1.5 m back, 0.5 deg.
  position = (np.hypot(2, 4.5) + 1.5) / 2
  want = {"position_mean": position, "position_median": position, "lateral_mean": 2.25,
          "longitudinal_mean": 1.75, "longitudinal_median": 1.75, "yaw_mean": 1.25,
          "position_within_1m": 0.0, "position_within_3m": 0.5, "position_within_5m": 1.0,
          "yaw_within_1deg": 0.5, "yaw_within_3deg": 1.0}
  for k, v in want.items():
    np.testing.assert_allclose(got["Ours (regression C)"][k], v, rtol=1e-4, atol=1e-5, err_msg=k)
  # The correlation's pose: 0.5 m left, 6 m along; 1 and 3 degrees off.
  np.testing.assert_allclose(got["Ours"]["position_mean"], 3.25, rtol=1e-5)
  np.testing.assert_allclose(got["Ours"]["lateral_mean"], 0.25, rtol=1e-5)
  np.testing.assert_allclose(got["Ours"]["yaw_mean"], 2.0, rtol=1e-4)
  # The prior: 10 m (6 along, 8 left) and 2 m (to the right).
  np.testing.assert_allclose(got["Start (GPS prior)"]["position_mean"], 6.0, rtol=1e-5)
  np.testing.assert_allclose(got["Start (GPS prior)"]["lateral_median"], 5.0, rtol=1e-5)
  np.testing.assert_allclose(got["w/o Sat (regression C)"]["longitudinal_mean"], 7.0, rtol=1e-5)
  # Sample 0 has the sharp correlation peak: the most confident half is it alone.
  half = got["Ours, 50 % most confident"]
  np.testing.assert_allclose(half["position_median"], 0.5, rtol=1e-5)
  assert half["position_within_1m"] == 1.0 and half["confidence_min"] > 0.99
  np.testing.assert_allclose(got["Ours, 100 % most confident"]["position_median"], 3.25, rtol=1e-5)


# --------------------------------------------------------------------------------------------------
# Padding


def all_padding(batch, pred):
  """The batch and prediction with every sample padding and every number garbage."""
  pad = {**batch, "sample_mask": np.zeros(B, bool)}
  garbage = jax.tree.map(lambda a: a * 7.0 + 3.0 if a.dtype.kind == "f" else a, pred)
  return pad, {**garbage, "point_mask": pred["point_mask"], "view_mask": pred["view_mask"]}


@pytest.mark.parametrize("name", sorted(evaluate.PROTOCOLS))
def test_a_padded_last_batch_counts_zero_times(name):
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, beta=1.1 * S0, dx=0.02, rigid=rigid_motion())
  once = run_protocol(name, config, [(batch, pred)])
  padded = run_protocol(name, config, [(batch, pred), all_padding(batch, pred)])
  assert padded.keys() == once.keys()
  for row in once:
    for k, v in once[row].items():
      np.testing.assert_allclose(padded[row][k], v, rtol=1e-6, err_msg=f"{row} {k}")


def test_every_host_runs_as_many_batches_and_every_record_counts_once(monkeypatch):
  config = smoke_config()
  config.eval_data.test_cross_area.args.num_samples = 5
  config.eval.batch_size = 4  # 2 per host
  source = data_sources.eval_sources(config)[SOURCE]
  data_config = evaluate.eval_data_config(config)
  counted = lambda batches: sorted(int(i) for b in batches for i in b["index"][b["sample_mask"]])
  # One host, the first 3 records (eval.max_samples): the last batch half padding.
  config.eval.batch_size = 2
  batches = list(evaluate._host_batches(SOURCE, evaluate._First(source, 3),
                                        evaluate.eval_data_config(config)))
  assert [b["sample_mask"].tolist() for b in batches] == [[True, True], [True, False]]
  assert counted(batches) == [0, 1, 2]
  # Two hosts: host 0 reads records 0, 2, 4 and host 1 records 1, 3, yet both run two batches
  # (the sharded predict and the gathers need every host), host 1's second one all padding.
  monkeypatch.setattr(jax, "process_count", lambda: 2)
  monkeypatch.setattr(hosts, "where", lambda flag: [])  # no other host to ask
  per_host = []
  for host in range(2):
    monkeypatch.setattr(jax, "process_index", lambda host=host: host)
    per_host.append(list(evaluate._host_batches(SOURCE, source, data_config)))
  assert [len(b) for b in per_host] == [2, 2]
  assert not per_host[1][1]["sample_mask"].any()
  assert counted(per_host[0] + per_host[1]) == [0, 1, 2, 3, 4]
  # Fewer records than hosts: refused alike on every host, naming the eval source.
  with pytest.raises(ValueError, match=f"source '{SOURCE}' has 1 samples, fewer than the 2 hosts"):
    next(evaluate._host_batches(SOURCE, evaluate._First(source, 1), data_config))


class Corrupt:
  """A source whose record `bad` cannot be read."""

  def __init__(self, source, bad):
    self.source, self.bad = source, bad

  def __len__(self):
    return len(self.source)

  def __getitem__(self, i):
    if i == self.bad:
      from satjax.data import BadSampleError
      raise BadSampleError(f"{SOURCE}/{i:06d}.png: truncated")
    return self.source[i]


TWO_HOSTS_READING = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {repo!r})
    from satjax import evaluate, hosts, trainer
    trainer.initialize_distributed("127.0.0.1:{port}", 2, int(sys.argv[1]))
    from satjax.data import sources
    from tests.test_evaluate import SOURCE, Corrupt, smoke_config
    config = smoke_config()
    config.eval_data.test_cross_area.args.num_samples = 5
    config.eval.batch_size = 2  # one record per host and batch
    data_config = evaluate.eval_data_config(config)
    source = sources.eval_sources(config)[SOURCE]
    counted = lambda b: b["index"][b["sample_mask"]].tolist()
    print("READ", json.dumps([counted(b) for b in evaluate._host_batches(SOURCE, source,
                                                                         data_config)]))
    read = []
    try:
      for b in evaluate._host_batches(SOURCE, Corrupt(source, 3), data_config):
        read.append(counted(b))
    except Exception as e:
      print("STOPPED", json.dumps([read, type(e).__name__, str(e)]))
    try:  # what process 0 alone does (pictures, tables) failing there
      hosts.on_host_0("drawing", lambda: open("/nonexistent/sample0.png", "wb"))
    except Exception as e:
      print("HOST0", json.dumps([type(e).__name__, str(e)]))
""")


def test_two_real_hosts_read_every_record_once_and_stop_together():
  """Host 0 reads records 0, 2, 4 and host 1 records 1, 3, then a batch of padding. Where host 1
  cannot read record 3, both stop at that batch: host 0 would otherwise go on into the predict's
  collectives and wait there for host 1 until JAX's coordinator aborted both. What host 0 alone
  does failing (pictures, tables) stops host 1 too. (That the first read's gather also lets a
  host compile 35 s late, past gloo's 30 s, was tried by hand: a test of it would sleep 35 s.)"""
  from conftest import free_port
  port = free_port()
  script = TWO_HOSTS_READING.format(repo=str(REPO), port=port)
  procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], env=user_env(), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
           for i in range(2)]
  try:
    outs = [p.communicate(timeout=200)[0] for p in procs]
  finally:  # hosts that wait for each other in vain would outlive the test
    for p in procs:
      p.kill()
  said = []
  for p, out in zip(procs, outs):
    assert p.returncode == 0, out[-3000:]
    lines = {line.split(" ", 1)[0]: json.loads(line.split(" ", 1)[1])
             for line in out.splitlines() if line.startswith(("READ ", "STOPPED ", "HOST0 "))}
    assert "STOPPED" in lines and "HOST0" in lines, out[-3000:]
    said.append(lines)
  assert [s["READ"] for s in said] == [[[0], [2], [4]], [[1], [3], []]]
  (read0, kind0, message0), (read1, kind1, message1) = (s["STOPPED"] for s in said)
  assert read0 == [[0]] and read1 == [[1]]
  assert kind1 == "BadSampleError" and f"{SOURCE}/000003.png: truncated" in message1
  assert kind0 == "FailedElsewhereError" and message0 == (
      f"eval source {SOURCE!r}: host(s) [1] could not read a record of their shard (their log "
      "names it)")
  assert said[0]["HOST0"][0] == "FileNotFoundError" and "/nonexistent" in said[0]["HOST0"][1]
  assert said[1]["HOST0"] == ["FailedElsewhereError",
                            "drawing failed on host 0 (its log says why)"]


# --------------------------------------------------------------------------------------------------
# Correlation confidence


def test_correlation_confidence_of_one_peak_a_flat_map_and_two_rival_peaks():
  config = hand_config()
  maps, search = corr_maps(config, [[(9, 9)], [(2, 3), (15, 16)]])
  conf = evaluate.correlation_confidence(maps, search, alpha=10.0)
  assert conf[0] > 0.999  # one sharp peak: all the mass on it
  np.testing.assert_allclose(conf[1], 0.5, atol=1e-6)  # two equal peaks far apart: half each
  # A flat map with its minimum in the middle: the mass within the radius is the disc's share
  # of the map.
  M = search.map_size
  flat = np.full((1, M, M), 2.0)
  flat[0, M // 2, M // 2] = 2.0 - 1e-9
  radius_m = 8.0
  conf = evaluate.correlation_confidence(flat, search, radius_m=radius_m)
  r, c = np.mgrid[:M, :M]
  disc = ((r - M // 2) ** 2 + (c - M // 2) ** 2 <= (radius_m / search.meters_per_pixel) ** 2)
  np.testing.assert_allclose(conf[0], disc.mean(), rtol=1e-6)
  assert 0.02 < conf[0] < 0.2


# --------------------------------------------------------------------------------------------------
# Tables and the RESULT line


PAPER_COLUMNS = {
    "mono_depth": ["AbsRel ↓", "SqRel ↓", "RMSE ↓", "RMSE_log ↓", "δ<1.25 ↑", "δ<1.25² ↑",
                   "δ<1.25³ ↑"],
    "pointcloud": ["Acc. mean ↓", "Acc. med. ↓", "Comp. mean ↓", "Comp. med. ↓", "N.C. mean ↑",
                   "N.C. med. ↑"],
}
PAPER_COLUMNS["video_depth"] = PAPER_COLUMNS["mono_depth"]
PAPER_COLUMNS["ablation"] = PAPER_COLUMNS["pointcloud"]


@pytest.mark.parametrize("name", sorted(evaluate.PROTOCOLS))
def test_markdown_table_has_the_paper_columns_and_one_row_per_method(name):
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, beta=1.2 * S0, rigid=rigid_motion())
  result = run_protocol(name, config, [(batch, pred)])
  table = evaluate.markdown_table(name, {"a": result, "b": result})
  lines = table.splitlines()
  assert lines.count("## a") == 1 and lines.count("## b") == 1
  header = next(line for line in lines if line.startswith("| |"))
  cells = [c.strip() for c in header.strip("|").split("|")][1:]
  if name in PAPER_COLUMNS:
    assert cells == PAPER_COLUMNS[name]
  else:  # Tables 4-5: location and orientation, mean and median
    for c in ("Loc. mean (m) ↓", "Loc. med. (m) ↓", "Yaw mean (°) ↓", "Yaw med. (°) ↓"):
      assert c in cells
  methods = [r for r in result if r != "scale error" and "most confident" not in r]
  for row in methods:
    rows = [line for line in lines if line.startswith(f"| {row} |")]
    assert len(rows) == 2, row  # once per source
    assert len(rows[0].strip("|").split("|")) == len(cells) + 1
  body = [line for line in lines if line.startswith("| ") and not line.startswith("| |")
          and "recall by confidence" not in line]
  assert len(body) == 2 * (len(methods) + sum("most confident" in r for r in result))
  if name == "video_depth":  # deltas in %, the scale error under the table
    assert "| Ours | 0.2000 |" in table and "| 100.00 | 100.00 | 100.00 |" in table
    assert ("Scale error, median |β/β̂ − 1|: Ours 0.2000; Ours, the correlation's β 0.0500; "
            "w/o Sat 0.5000") in table


RESULT_KEYS = ["scale_err_sat", "scale_err_nosat", "absrel_sat", "absrel_nosat", "absrel_gtscale",
               "loc_median_m", "yaw_median_deg", "wall_s"]


def parse_result_line(line):
  assert line.startswith("RESULT "), line
  pairs = [p.split("=") for p in line.split()[1:]]
  return {k: float(v) for k, v in pairs}


def test_result_line_has_exactly_the_documented_keys():
  config = hand_config()
  batch, dense = hand_batch()
  pred = hand_pred(config, batch, dense, beta=1.2 * S0)
  results = {p: {"src": run_protocol(p, config, [(batch, pred)])}
             for p in ("video_depth", "localization")}
  values = parse_result_line(evaluate.result_line(results, 12.5))
  assert list(values) == RESULT_KEYS
  np.testing.assert_allclose([values[k] for k in RESULT_KEYS], [
      0.2, 0.5, 0.2, 0.5, 0.0, 3.25, results["localization"]["src"]["Ours"]["yaw_median"], 12.5],
      atol=1e-4)
  # Without localisation (and without the satellite's correlation) the keys stay.
  values = parse_result_line(evaluate.result_line({"mono_depth": results["video_depth"]}, 1.0))
  assert list(values) == RESULT_KEYS and math.isnan(values["loc_median_m"])
  del results["localization"]["src"]["Ours"]  # a model without the satellite: regression C
  values = parse_result_line(evaluate.result_line(results, 1.0))
  np.testing.assert_allclose(values["loc_median_m"], (np.hypot(2, 4.5) + 1.5) / 2, rtol=1e-4)


# --------------------------------------------------------------------------------------------------
# Other methods' predictions from a file


def write_predictions(path, **arrays):
  np.savez(path, **arrays)
  return str(path)


@pytest.mark.parametrize("name", list(evaluate.PROTOCOLS))
def test_a_pooled_block_is_the_protocol_over_every_sources_samples(name):
  config = hand_config()
  (b1, d1), (b2, d2) = hand_batch(0), hand_batch(1)
  second = hand_pred(config, b2, d2, beta=1.2 * S0, dx=0.05)  # other scales, other errors
  second["pose"] = second["pose"] + [2.0, -1.0, 0.1]
  second["position_corr"] = second["position_corr"] + [0.5, 3.0]
  batches = [(b1, hand_pred(config, b1, d1)), (b2, second)]
  parts = []
  for batch, pred in batches:  # one source each
    parts.append(evaluate.PROTOCOLS[name](config, {}))
    parts[-1].update(batch, pred)
  empty = evaluate.PROTOCOLS[name](config, {})  # a source without records adds nothing
  got = evaluate.PROTOCOLS[name].pooled([parts[0], empty, parts[1]]).result()
  want = run_protocol(name, config, batches)  # one source holding both
  assert list(got) == list(want)
  for row, values in want.items():
    assert list(got[row]) == list(values), row
    np.testing.assert_allclose([got[row][k] for k in values], list(values.values()), rtol=1e-12,
                               err_msg=row)
  alone = [part.result()["Ours"] for part in parts]  # and the pool's means are neither source's
  for k, v in got["Ours"].items():
    if "median" not in k and all(math.isfinite(a[k]) for a in alone) and alone[0][k] != alone[1][k]:
      assert v not in (alone[0][k], alone[1][k]), k


def test_pooled_blocks_name_distinct_eval_sources_and_an_empty_one_is_off():
  config = smoke_config()
  source = next(iter(config.eval_data))
  for pooled, match in (({"all": (source, "nowhere")}, r"unknown: \['nowhere'\]"),
                        ({"all": (source, source)}, "must name distinct"),
                        ({source: (source,)}, "also an eval_data source")):
    config.eval.pooled = pooled
    with pytest.raises(ValueError, match=match):
      evaluate.evaluate(config, None, "/nonexistent", ("localization",))
  config.eval.pooled = {"all": (), "one": source}
  assert evaluate._pooled_sources(config) == {"one": (source,)}


def test_prediction_file_rows_appear_with_their_numbers(tmp_path):
  batch, dense = hand_batch()
  true = batch["gps_true"][:2]
  path = write_predictions(tmp_path / "other.npz", source=np.array([SOURCE, SOURCE]),
                           index=np.array([1, 0]), depth=0.9 * dense[[1, 0]],
                           pose=offset(true[[1, 0]], 0, 2))  # 2 m to the left
  config = hand_config(baselines={"Other": path})
  files = evaluate.load_prediction_files(config)
  extra = evaluate._predictions_for(files, config, SOURCE, 2)
  pred = hand_pred(config, batch, dense)
  for name in ("mono_depth", "video_depth"):
    got = run_protocol(name, config, [(batch, pred)], extra)
    np.testing.assert_allclose(got["Other (Pred)"]["abs_rel"], 0.1, rtol=1e-5)
    assert got["Other (GT scale)"]["abs_rel"] < 1e-6  # 0.9 x GT, at its own scale: the GT
  got = run_protocol("localization", config, [(batch, pred)], extra)
  other = got["Other (Pred)"]
  np.testing.assert_allclose([other["lateral_mean"], other["longitudinal_mean"],
                              other["position_median"]], [2.0, 0.0, 2.0], atol=1e-5)
  assert "Other (Pred)" not in run_protocol("pointcloud", config, [(batch, pred)], extra)
  # A file of depth only gives no localisation row.
  path = write_predictions(tmp_path / "depth_only.npz", source=np.array([SOURCE] * 2),
                           index=np.array([0, 1]), depth=dense[:2])
  config = hand_config(baselines={"Depth": path})
  extra = evaluate._predictions_for(evaluate.load_prediction_files(config), config, SOURCE, 2)
  assert "Depth (Pred)" not in run_protocol("localization", config, [(batch, pred)], extra)
  # A scale-free method, each sample's depth off by its own factor: its GT-scale row finds them.
  factor = np.array([0.3, 7.0])[:, None, None, None]
  path = write_predictions(tmp_path / "free.npz", source=np.array([SOURCE] * 2),
                           index=np.array([0, 1]), depth=factor * dense[:2])
  config = hand_config(baselines={"Free": path})
  extra = evaluate._predictions_for(evaluate.load_prediction_files(config), config, SOURCE, 2)
  got = run_protocol("video_depth", config, [(batch, pred)], extra)
  assert got["Free (Pred)"]["abs_rel"] > 0.6 and got["Free (GT scale)"]["abs_rel"] < 1e-6


def test_prediction_files_that_do_not_fit_are_rejected_naming_the_file(tmp_path):
  _, dense = hand_batch()
  good = dict(source=np.array([SOURCE] * 2), index=np.array([0, 1]), depth=dense[:2])
  cases = [({"index": None}, "needs 'source' and 'index'"),
           ({"depth": None}, "needs 'depth', 'pose' and/or 'points'"),
           ({"points": np.zeros((2, N, H, W))}, "'points' must be"),
           ({"points": np.zeros((2, N, H, 4, 3))}, rf"each 'points' must be \({N}, {H}, {W}, 3\)"),
           ({"source": np.array(["nowhere", SOURCE])}, r"sources \['nowhere'\] are not in"),
           ({"index": np.array([1, 1])}, "record 1 of 'test_cross_area' appears twice"),
           ({"pose": np.zeros((2, 2))}, "'pose' must be"),
           ({"index": np.array([0, 2])}, r"no prediction of 'test_cross_area' records \[1\]"),
           ({"depth": dense[:2, :, :4]}, rf"each 'depth' must be \({N}, {H}, {W}\)"),
           ({"depth": (1000 * dense[:2]).astype(np.uint16)}, "'depth' must be a float array"),
           ({"depth": np.where(np.arange(2)[:, None, None, None] == 1, np.nan, dense[:2])},
            "'depth' of record 1 of 'test_cross_area' is not finite")]
  for k, (change, message) in enumerate(cases):
    arrays = {key: v for key, v in {**good, **change}.items() if v is not None}
    path = write_predictions(tmp_path / f"bad{k}.npz", **arrays)
    config = hand_config(baselines={"Bad": path})
    with pytest.raises(ValueError, match=message) as info:
      files = evaluate.load_prediction_files(config)
      evaluate._predictions_for(files, config, SOURCE, 2)
    assert path in str(info.value)
  np.save(tmp_path / "one.npy", dense[:2])
  (tmp_path / "text.npz").write_text("source,index\n")
  # A zip cut short (it was a BadZipFile traceback) and an object array (its message named no
  # file): members that np.load opens but cannot read.
  whole = (tmp_path / "bad0.npz").read_bytes()
  (tmp_path / "cut.npz").write_bytes(whole[:len(whole) // 2])
  np.savez(tmp_path / "objects.npz", source=np.array([SOURCE, None], object), index=np.arange(2))
  for path, message in ((tmp_path / "nowhere.npz", "no such file"),
                        (tmp_path / "one.npy", "a prediction file is an .npz .*not one array"),
                        (tmp_path / "text.npz", "not a prediction file"),
                        (tmp_path / "cut.npz", "not a prediction file .*: File is not a zip file"),
                        (tmp_path / "objects.npz", "not a prediction file .*allow_pickle=False")):
    with pytest.raises(ValueError, match=rf"config.eval.baselines.Bad = '{path}': {message}"):
      evaluate.load_prediction_files(hand_config(baselines={"Bad": str(path)}))


# --------------------------------------------------------------------------------------------------
# eval.py on a trained smoke run


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("run")
  trainer.train_and_evaluate(smoke_config(), str(workdir))  # 4 steps, checkpoints 2, 3, 4
  return workdir


def user_env():
  """A user's environment for eval.py: the repo importable, one CPU device (not the suite's 8)."""
  return {**os.environ, "PYTHONPATH": str(REPO), "XLA_FLAGS": " ".join(
      f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)}


def run_eval_py(*args, home=None):
  env = user_env()
  if home is not None:  # eval.py's own default compilation cache, under this home
    env["HOME"] = str(home)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
  return subprocess.run([sys.executable, str(REPO / "eval.py"), f"--config={SMOKE}", *args],
                        env=env, capture_output=True, text=True, timeout=600, cwd=REPO)


@pytest.fixture(scope="module")
def eval_py(trained, tmp_path_factory):
  home = tmp_path_factory.mktemp("home")
  run = run_eval_py(f"--workdir={trained}", "--protocol=mono_depth", "--protocol=localization",
                    "--checkpoint_step=3", home=home)
  assert run.returncode == 0, run.stderr[-3000:]
  return run, trained, home


def test_eval_py_keeps_its_compiled_programs_for_the_next_run(eval_py):
  _, _, home = eval_py
  assert list((home / ".cache" / "satjax" / "jax").iterdir())


def test_eval_py_prints_and_writes_the_tables_of_the_step_it_was_given(eval_py):
  run, workdir, _ = eval_py
  out = run.stdout
  assert "# mono_depth" in out and "# localization" in out and "# video_depth" not in out
  for name in ("mono_depth", "localization"):
    table = (workdir / "eval" / f"{name}.md").read_text()
    assert table in out
    data = json.loads((workdir / "eval" / f"{name}.json").read_text(),
                      parse_constant=lambda c: pytest.fail(f"{name}.json holds {c}"))
    assert data["step"] == 3 and list(data["results"]) == [SOURCE]
  assert not (workdir / "eval" / "video_depth.json").exists()
  result = [line for line in out.splitlines() if line.startswith("RESULT ")]
  assert len(result) == 1 and list(parse_result_line(result[0])) == RESULT_KEYS
  assert list((workdir / "eval" / "pictures" / SOURCE).glob("sample0_*.png"))


def test_eval_py_on_two_hosts_is_the_one_host_evaluation(eval_py, tmp_path):
  """Each host reads its shard of the source and predicts its rows of one global batch; the
  gathered statistics give eval_py's one-host results, and every host prints the same tables."""
  _, trained, _ = eval_py
  workdir = tmp_path / "run"
  shutil.copytree(trained / "checkpoints", workdir / "checkpoints")
  from conftest import free_port
  port = free_port()
  args = [str(REPO / "eval.py"), f"--config={SMOKE}", f"--workdir={workdir}",
          "--protocol=mono_depth", "--protocol=localization", "--checkpoint_step=3",
          "--config.mesh_shape=(2, 1)", f"--coordinator_address=127.0.0.1:{port}",
          "--num_processes=2"]
  procs = [subprocess.Popen([sys.executable, *args, f"--process_id={i}"], env=user_env(),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
           for i in range(2)]
  outs = [p.communicate(timeout=600)[0] for p in procs]
  for p, out in zip(procs, outs):
    assert p.returncode == 0, out[-3000:]
  tables = [[line for line in out.splitlines() if line.startswith("|")] for out in outs]
  assert tables[0] and tables[0] == tables[1]
  for name in ("mono_depth", "localization"):
    got = json.loads((workdir / "eval" / f"{name}.json").read_text())
    want = json.loads((trained / "eval" / f"{name}.json").read_text())
    assert got["step"] == want["step"] == 3
    assert list(got["results"][SOURCE]) == list(want["results"][SOURCE])
    for row, values in want["results"][SOURCE].items():
      for k, v in values.items():
        mine = got["results"][SOURCE][row][k]
        if v is None:  # not defined on this split (nothing counted)
          assert mine is None, (name, row, k)
        else:  # Pi3's IRLS fit (weights 1 / residual) amplifies the forward's last bits
          tol = dict(rtol=1e-3, atol=1e-3) if "GT scale" in row else dict(rtol=1e-4, atol=1e-6)
          np.testing.assert_allclose(mine, v, **tol, err_msg=f"{name} {row} {k}")


def test_eval_py_without_a_run_its_step_or_its_config_says_so_without_a_traceback(tmp_path,
                                                                                 trained):
  missing = tmp_path / "nowhere"
  run = run_eval_py(f"--workdir={missing}")
  assert run.returncode != 0 and "holds no run" in run.stderr, run.stderr[-2000:]
  assert "Traceback" not in run.stderr and not missing.exists()
  run = run_eval_py(f"--workdir={trained}", "--checkpoint_step=99")
  assert run.returncode != 0 and "no checkpoint of step 99" in run.stderr, run.stderr[-2000:]
  assert "there are [3, 4]" in run.stderr and "Traceback" not in run.stderr
  # Another seed draws another random base: not the model the checkpoint was trained with.
  run = run_eval_py(f"--workdir={trained}", "--config.seed=1")
  assert run.returncode != 0 and re.search(
      r"trained on a random base \(config.seed = 0\); this config's base, a random base "
      r"\(config.seed = 1\), has other weights", run.stderr), run.stderr[-2000:]
  assert "Traceback" not in run.stderr
  (tmp_path / "a_file").write_text("")
  run = run_eval_py(f"--workdir={tmp_path / 'a_file'}")
  assert run.returncode != 0 and "is a file" in run.stderr and "Traceback" not in run.stderr
  # A record it cannot read (a patch too small for the camera, here): named, not a traceback.
  run = run_eval_py(f"--workdir={trained}", "--protocol=localization",
                    "--config.eval_data.test_cross_area.args.settings.sat_size=8")
  assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr[-2000:]
  assert re.fullmatch(r"eval.py: test_cross_area\[\d\]: satellite: camera 0 at .* m lies outside "
                      r"the 8 px patch of \+-12.8 m", run.stderr.strip().splitlines()[-1])
  # A config with nothing to evaluate (evaluate.check_config's refusals): before any restore.
  run = run_eval_py(f"--workdir={trained}", "--config.eval.protocols=()")
  assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr[-2000:]
  assert "eval.py: no protocol to run: config.eval.protocols is empty" in run.stderr


def test_a_step_folder_that_holds_no_checkpoint_is_named(tmp_path, trained):
  # Orbax takes any folder named like a step for one; restoring it was a KeyError traceback.
  shutil.copytree(trained / "checkpoints", tmp_path / "run" / "checkpoints")
  (tmp_path / "run" / "checkpoints" / "9").mkdir()
  with pytest.raises(checkpoint.IncompleteCheckpointError,
                     match=r"checkpoints/9 is not a complete checkpoint .*delete that folder"):
    trainer.restore_for_eval(smoke_config(), str(tmp_path / "run"), None)


def test_evaluation_reads_every_record_or_stops_naming_the_one_it_cannot():
  from satjax.data import BadSampleError
  config = smoke_config()
  config.data.skip_bad_samples = True  # training's choice; an evaluation counts every record
  source = Corrupt(data_sources.eval_sources(config)[SOURCE], 1)
  with pytest.raises(BadSampleError, match="000001.png: truncated"):
    list(pipeline.build_dataset(source, evaluate.eval_data_config(config)))
  # The evaluation's reader names the record by its eval source, as the config does.
  with pytest.raises(BadSampleError, match=rf"^{SOURCE}\[1\]: {SOURCE}/000001.png: truncated"):
    list(evaluate._host_batches(SOURCE, source, evaluate.eval_data_config(config)))


def test_what_evaluate_refuses_is_found_before_a_checkpoint_is_read():
  mesh = sharding.make_mesh((2, 1))
  evaluate.check_config(smoke_config(), ("localization",), mesh)
  for change, protocols, says in (
      (lambda c: c.update(task="base"), ("localization",), "config.task = 'base': only the metric"),
      (lambda c: None, (), "no protocol to run"),
      (lambda c: None, ("nope",), r"unknown evaluation protocol\(s\) \['nope'\]"),
      (lambda c: c.eval.update(batch_size=3), ("localization",),
       r"config.eval.batch_size \(3\) must be divisible by the 2 devices")):
    config = smoke_config()
    change(config)
    with pytest.raises(ValueError, match=says):
      evaluate.check_config(config, protocols, mesh)


@pytest.fixture(scope="module")
def restored(trained):
  """The full params of step 3 of the trained run: eval.py's, and (4 steps from a random init:
  as good as random) the fixture runs' tiny model."""
  params, step, setup = trainer.restore_for_eval(smoke_config(), str(trained), 3)
  return params, step, setup.mesh


def test_in_process_evaluation_matches_eval_py_and_scores_a_prediction_file(eval_py, restored,
                                                                            tmp_path, monkeypatch):
  _, workdir, _ = eval_py
  params, step, mesh = restored
  config = smoke_config()
  # A prediction file from the ground truth the pipeline gives: depth 0.9 x GT, poses 2 m left.
  source = data_sources.eval_sources(config)[SOURCE]
  records = {}
  for batch in pipeline.build_dataset(source, evaluate.eval_data_config(config)):
    for b in np.flatnonzero(batch["sample_mask"]):
      records[int(batch["index"][b])] = (batch["depth"][b], batch["gps_true"][b])
  assert sorted(records) == list(range(len(source)))
  index = np.array(sorted(records))
  path = write_predictions(tmp_path / "other.npz", source=np.array([SOURCE] * len(index)),
                           index=index, depth=0.9 * np.stack([records[i][0] for i in index]),
                           pose=offset(np.stack([records[i][1] for i in index]), 0, 2))
  config.eval.baselines = {"Other": path}
  reads, read = [], evaluate._read_npz
  monkeypatch.setattr(evaluate, "_read_npz", lambda *a: reads.append(a) or read(*a))
  host_0, on_host_0 = [], hosts.on_host_0
  monkeypatch.setattr(hosts, "on_host_0", lambda what, fn: (host_0.append(what),
                                                           on_host_0(what, fn)))
  protocols = tuple(evaluate.PROTOCOLS)
  files = evaluate.check_config(config, protocols, mesh)  # as eval.py: checked before restoring
  results = evaluate.evaluate(config, params, str(tmp_path), protocols, step, mesh, files)
  assert len(reads) == 1  # checked and used: a large file is read once
  # What process 0 alone does, every host told whether it failed (two hosts: test above).
  eval_dir = tmp_path / "eval"
  assert host_0 == [f"drawing the pictures in {eval_dir / 'pictures' / SOURCE}",
                    f"writing the tables in {eval_dir}"]
  assert list((eval_dir / "pictures" / SOURCE).glob("*.png"))
  assert (eval_dir / "ablation.md").exists()
  for name, by_source in results.items():  # the synthetic world has dense depth: all defined
    for row, values in by_source[SOURCE].items():
      assert all(math.isfinite(v) for v in values.values()), (name, row, values)
  reference = json.loads((workdir / "eval" / "mono_depth.json").read_text())["results"][SOURCE]
  for row, values in reference.items():
    if row != "Other (Pred)":
      for k, v in values.items():
        np.testing.assert_allclose(results["mono_depth"][SOURCE][row][k], v, rtol=1e-4,
                                   err_msg=f"{row} {k}")
  np.testing.assert_allclose(results["mono_depth"][SOURCE]["Other (Pred)"]["abs_rel"], 0.1,
                             rtol=1e-5)
  other = results["localization"][SOURCE]["Other (Pred)"]
  np.testing.assert_allclose([other["lateral_mean"], other["longitudinal_mean"]], [2.0, 0.0],
                             atol=1e-4)


def test_bfloat16_evaluation_holds_the_weights_it_casts_and_predicts_the_same(restored, trained):
  from satjax import sharding, static_config
  from satjax.models import satmetric
  params, _, mesh = restored
  config = smoke_config()
  config.model.pi3.compute_dtype = "bfloat16"
  model = static_config.to_dataclass(satmetric.SatMetricConfig, config.model)
  batch_sh = sharding.batch_sharding(mesh)
  predict = evaluate.make_predict(model, evaluate._objective_config(config), batch_sh)
  source = data_sources.eval_sources(config)[SOURCE]
  host = next(iter(pipeline.build_dataset(source, evaluate.eval_data_config(config))))
  batch = pipeline.make_global_batch(host, batch_sh)
  held = evaluate.held_for_inference(model, predict, params, batch)
  dtypes = [x.dtype for x in jax.tree.leaves(held)]
  assert jnp.bfloat16 in dtypes and jnp.float32 in dtypes  # the float32 heads keep theirs
  ours, theirs = predict(held, batch), predict(params, batch)
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree.leaves(theirs)):
    np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
  f32 = static_config.to_dataclass(satmetric.SatMetricConfig, smoke_config().model)
  assert evaluate.held_for_inference(f32, predict, params, batch) is params
  # eval.py's restore of the bfloat16 model reads the checkpoint straight into those dtypes, to
  # the same bits: no float32 copy beside them, and nothing left for evaluate to cast.
  direct, _, _ = trainer.restore_for_eval(config, str(trained), 3)
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(direct), jax.tree.leaves(held)):
    assert a.dtype == b.dtype, jax.tree_util.keystr(path)
    np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
  again = evaluate.held_for_inference(model, predict, direct, batch)
  assert all(a is b for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(direct)))


# --------------------------------------------------------------------------------------------------
# Every protocol on the dataset fixtures


def fixture_config(root):
  c = smoke_config()  # the smoke shapes: one compiled predict for every source and folder
  folder = root / "nuscenes_mini"
  expected = json.loads((folder / "expected.json").read_text())
  sample = next(iter(expected["samples"].values()))
  from satjax.data import nuscenes
  cameras = tuple(cam for cam in nuscenes.CAMERAS if cam in sample)[:2]
  c.eval_data = ml_collections.ConfigDict({
      "kitti": dict(kind="kitti", args=dict(root=str(root / "kitti_cvl_mini"), split="test1",
                                            num_views=3, noise="eval", depth="auto")),
      "oxford": dict(kind="oxford", args=dict(root=str(root / "oxford_cvl_mini"), split="val",
                                              noise="eval")),
      "nuscenes": dict(kind="nuscenes", args=dict(root=str(folder), version=expected["version"],
                                                  noise="eval", cameras=cameras)),
  })
  c.eval.protocols = tuple(evaluate.PROTOCOLS)
  c.eval.max_samples = 3  # batches of 2: the second one padded
  c.eval.icp_threshold = 1.0
  return c


def test_every_protocol_runs_on_the_dataset_fixtures(dataset_fixtures, restored, tmp_path,
                                                     monkeypatch):
  config = fixture_config(dataset_fixtures)
  params, _, mesh = restored
  seen, lengths = {}, {}
  real = evaluate._host_batches

  def recorded(name, source, data_config):
    seen[name] = []
    lengths[name] = len(source)
    for batch in real(name, source, data_config):
      seen[name].append(batch)
      yield batch

  monkeypatch.setattr(evaluate, "_host_batches", recorded)
  config.eval.pooled = {"all": ("kitti", "oxford", "nuscenes")}
  results = evaluate.evaluate(config, params, str(tmp_path), step=0, mesh=mesh)
  assert set(results) == set(evaluate.PROTOCOLS)
  finite = lambda row: all(math.isfinite(v) for v in row.values())
  counts = {}
  for source in ("kitti", "oxford", "nuscenes"):
    batches = seen[source]
    mask = np.concatenate([b["sample_mask"] for b in batches])
    assert mask.sum() == min(3, lengths[source])  # every record once (max_samples = 3)
    counts[source] = int(mask.sum())
    valid = np.concatenate([(b["depth"] > 0) & b["view_mask"][..., None, None]
                            & b["sample_mask"][:, None, None, None] for b in batches])
    has_depth = bool(valid.any())
    has_cloud = bool((valid.reshape(len(valid), -1).sum(-1) >= evaluate.MIN_SCENE_POINTS).any())
    # Oxford has no depth. KITTI's lidar keeps a few pixels at the smoke size (nuScenes' none: the
    # pipeline resizes sparse depth by nearest sampling).
    assert has_depth == (source != "oxford") or source == "nuscenes"
    loc = results["localization"][source]
    for row in ("Ours", "Ours (regression C)", "Start (GPS prior)", "w/o Sat (regression C)",
                "Ours, 50 % most confident"):
      assert finite(loc[row]), (source, row, loc[row])
    for name in ("mono_depth", "video_depth"):
      rows = results[name][source]
      for row in ("Ours", "Ours, GT scale", "Pi3, GT scale", "w/o Sat"):
        assert finite(rows[row]) if has_depth else all(map(math.isnan, rows[row].values())), (
            name, source, row)
      assert math.isfinite(rows["scale error"]["Ours"]) == has_depth
    for name in ("pointcloud", "ablation"):
      for row, values in results[name][source].items():
        assert finite(values) if has_cloud else all(map(math.isnan, values.values())), (
            name, source, row)
  # The pooled block: the three sources' samples as one set (a mean over samples weighs each
  # source by its count).
  loc = results["localization"]
  for row in ("Ours", "Start (GPS prior)"):
    want = sum(counts[s] * loc[s][row]["position_mean"] for s in counts) / sum(counts.values())
    np.testing.assert_allclose(loc["all"][row]["position_mean"], want, rtol=1e-9)
  # Undefined numbers are null in the files (standard JSON), and every table is written.
  for name in evaluate.PROTOCOLS:
    data = json.loads((tmp_path / "eval" / f"{name}.json").read_text(),
                      parse_constant=lambda c: pytest.fail(f"{name}.json holds {c}"))
    assert list(data["results"]) == [*config.eval_data, "all"]
    assert (tmp_path / "eval" / f"{name}.md").read_text().count("## ") == 4
    if name == "pointcloud":
      assert data["results"]["oxford"]["Ours"]["acc_mean"] is None


def test_tables_written_on_a_full_disk_leave_the_earlier_ones_whole(tmp_path, monkeypatch):
  """A sweep reads eval/<protocol>.json to know a run finished: one cut short by a full disk (or a
  kill) made it raise a JSONDecodeError on every resume, instead of evaluating again."""
  from conftest import fill_the_disk
  from satjax import optim, writer
  config = smoke_config()
  setup = trainer.make_setup(config, 1)
  params = optim.merge(*trainer.init_params(setup, config))
  earlier = {"step": 1, "results": {}}
  (tmp_path / "eval").mkdir()
  (tmp_path / "eval" / "localization.json").write_text(json.dumps(earlier))
  fill_the_disk(monkeypatch, evaluate, writer)
  with pytest.raises(OSError, match="No space left"):
    evaluate.evaluate(config, params, str(tmp_path), ("localization",), 2, setup.mesh)
  assert json.loads((tmp_path / "eval" / "localization.json").read_text()) == earlier
  assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["localization.json",
                                                                  "pictures"]


def test_pictures_draw_the_views_the_model_saw(tmp_path, monkeypatch):
  """With only view-0 protocols the pictures come from a prediction on view 0 alone: the point
  cloud holds that view's points, not those of views the model never saw. The depth panel's
  truth is what the depth tables score: none at or beyond eval.max_depth."""
  from satjax import viz
  config = hand_config()
  batch, dense = hand_batch()
  batch["images"] = np.full((B, N, H, W, 3), 0.5, np.float32)
  seen = evaluate.only_view_0(batch)
  pred = hand_pred(config, seen, dense)
  pred["conf"] = np.full((B, N, H, W), 10.0)  # every point trusted
  truth, panel = [], viz.depth_panel
  monkeypatch.setattr(viz, "depth_panel", lambda image, p, gt: (truth.append(gt),
                                                                panel(image, p, gt))[1])
  gt = np.asarray(batch["depth"][0, 0])
  config.eval.max_depth = float(np.median(gt[gt > 0]))
  evaluate.draw_pictures(str(tmp_path), config, batch, pred, count=1)
  points, _, _ = viz.read_ply(tmp_path / "sample0_points.ply")
  assert len(points) == H * W
  far = gt >= config.eval.max_depth
  assert far.any() and (gt[~far] > 0).any()
  np.testing.assert_array_equal(truth[0], np.where(far, 0.0, gt))


def test_correlation_placement_moves_camera_0_to_the_correlations_pose():
  # A level camera at (3, -2) looking along 40 degrees, tilted down a little; the correlation says
  # (-1.5, 4) at 55 degrees. The move is a rigid turn about z: camera 0 lands there, height and
  # tilt kept, and distances between points unchanged.
  camera = geo.level_camera_to_world(np.array([3.0, -2.0]), 1.6, np.radians(40.0))
  tilt = np.eye(4)
  tilt[1:3, 1:3] = [[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]]
  camera = camera @ tilt
  place = evaluate.correlation_placement(camera, np.array([-1.5, 4.0]), np.radians(55.0))
  np.testing.assert_allclose(geo.ground_pose(place @ camera), [-1.5, 4.0, np.radians(55.0)],
                             atol=1e-12)
  np.testing.assert_allclose((place @ camera)[2], camera[2], atol=1e-12)
  np.testing.assert_allclose(place[:3, :3] @ place[:3, :3].T, np.eye(3), atol=1e-12)
  np.testing.assert_allclose(place[2], [0, 0, 1, 0], atol=1e-12)
