"""satjax.metrics against the peers' reference values (metric fixtures) and independent oracles.

Every case, configuration, mode, threshold and expected value comes from the fixture files, so the
tests run unchanged on another folder of the same format (env SATJAX_METRIC_FIXTURES). The
`*_float64` entries are the reference; float64 runs use jax.enable_x64. Tolerances are the README's
(section 7) unless a comment says why not. Localisation has no peer fixture: its tests build poses
whose errors are known by construction.
"""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax import metrics
from satjax.data import geo

close = np.testing.assert_allclose

DTYPES = {"float32": jnp.float32, "float64": jnp.float64}

# README section 7, (float64, float32) rtol per alignment mode. irls_scale in float64 is 1e-6,
# not the README's 1e-8: its ten unconverged steps with weights 1/(|r| + 1e-8) amplify the
# summation order, so XLA's sums land 2.7e-8 (scale) and 7.7e-8 (abs_rel) from torch's on
# depth_video seq1, where numpy's np.sum and math.fsum already disagree by 9e-9.
DEPTH_RTOL = {"median": (1e-9, 1e-5), "lstsq_scale_shift": (1e-9, 1e-5), "metric": (1e-9, 1e-5),
              "irls_scale": (1e-6, 2e-2), "lad2_scale_shift_adam": (1e-8, 1e-2)}
DELTA_RTOL = 1e-6  # README 1.4: the peer's deltas are float32 means even in its float64 run
PEER_DEPTH_ARGS = {"max_depth": "max_depth", "post_clip_max": "post_clip_max", "lr": "adam_lr",
                   "use_gpu": None}
OUR_DEPTH_KEYS = {"recovered_scale": "scale", "recovered_shift": "shift",
                  "rmse_log": "log_rmse", "a1": "delta_1.25", "a2": "delta_1.25^2",
                  "a3": "delta_1.25^3"}  # Pi3's and monodepth2's names -> ours


def _load(folder, stem):
  with np.load(folder / f"{stem}.npz") as z:
    arrays = {k: z[k] for k in z.files}
  return json.loads((folder / f"{stem}.json").read_text()), arrays


def _x64(dtype_name):
  return jax.enable_x64(dtype_name == "float64")


# --------------------------------------------------------------------------------------------------
# Depth (Pi3)


def _depth_kwargs(config):
  unknown = set(config) - set(PEER_DEPTH_ARGS)
  assert not unknown, f"depth config with arguments this test cannot map: {unknown}"
  return {PEER_DEPTH_ARGS[k]: v for k, v in config.items() if PEER_DEPTH_ARGS[k]}


def _depth_units(kind, arrays):
  """[(pred, gt, pooled_ndim)]: the frames of depth_mono in one batch, or one per video sequence."""
  if kind == "mono":
    return [(arrays["pred"], arrays["gt"], 2)]
  seqs = sorted(int(m.group(1)) for k in arrays if (m := re.fullmatch(r"seq(\d+)_pred", k)))
  assert seqs, "no seqK_pred arrays in depth_video.npz"
  return [(arrays[f"seq{i}_pred"][None], arrays[f"seq{i}_gt"][None], 3) for i in seqs]


def _unit_rows(m):
  """depth_metrics output (B,) -> B dicts of floats."""
  return [{k: float(v[i]) for k, v in m.items()} for i in range(len(m["valid_pixels"]))]


def _check_depth_row(got, ref, rtol, delta_atol, shift_atol, where):
  for key, want in ref.items():
    ours = OUR_DEPTH_KEYS.get(key, key)
    have, msg = got[ours], f"{where}: {key}"
    if key == "valid_pixels":
      assert have == want, msg
    elif ours.startswith("delta"):
      close(have, want, rtol=max(rtol, DELTA_RTOL), atol=delta_atol, err_msg=msg)
    elif key == "recovered_shift":
      close(have, want, rtol=rtol, atol=shift_atol, err_msg=msg)
    else:
      close(have, want, rtol=rtol, err_msg=msg)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", ["mono", "video"])
def test_depth_vs_pi3(metric_fixtures, kind, dtype):
  fx, arrays = _load(metric_fixtures, f"depth_{kind}")
  units = _depth_units(kind, arrays)
  unit_key = "per_frame" if kind == "mono" else "per_sequence"
  gt_all = np.concatenate([g[g > 0] for _, g, _ in units])
  refs = ["float64"] if dtype == "float64" else ["float64", "float32"]
  with _x64(dtype):
    units = [(jnp.asarray(p, DTYPES[dtype]), jnp.asarray(g, DTYPES[dtype]), nd)
             for p, g, nd in units]
    for config_name, config in fx["configs"].items():
      kwargs = _depth_kwargs(config)
      modes = {m: e for m, e in fx["expected"][config_name].items() if not m.startswith("_")}
      assert modes, f"no modes under {config_name}"
      for mode, expected in modes.items():
        rtol = DEPTH_RTOL[mode][dtype == "float32"]
        # Shifts of the scale-only modes are ~1e-16 read-backs: compare them on a depth scale.
        shift_atol = rtol * float(np.mean(gt_all))
        per_unit = [metrics.depth_metrics(p, g, mode, pooled_ndim=nd, **kwargs)
                    for p, g, nd in units]
        rows = [r for m in per_unit for r in _unit_rows(m)]
        dataset = metrics.summarize(metrics.merge(*map(metrics.depth_stats, per_unit)))
        for ref in refs:
          want_rows = expected[f"{unit_key}_{ref}"]
          assert len(rows) == len(want_rows), f"{config_name}/{mode}: unit count"
          for i, (got, want) in enumerate(zip(rows, want_rows)):
            # float32: a pixel may flip across a threshold (1/n, README 7), and an alignment
            # that is only within rtol moves up to about rtol of the pixels across one.
            delta_atol = 0.0 if dtype == "float64" else max(1 / want["valid_pixels"], rtol)
            _check_depth_row(got, want, rtol, delta_atol, shift_atol,
                             f"{kind} {dtype} {config_name}/{mode}/{unit_key}[{i}] vs {ref}")
          delta_atol = 0.0 if dtype == "float64" else max(1 / len(gt_all), rtol)
          _check_depth_row(dataset, expected[f"dataset_average_{ref}"], rtol, delta_atol, 0.0,
                           f"{kind} {dtype} {config_name}/{mode}/dataset_average vs {ref}")


def test_depth_torch_lower_median_not_numpy(metric_fixtures):
  # The 'median' mode's scale is torch's lower median ratio; the fixture's side computation
  # gives both conventions, which differ on frames with an even valid count.
  fx, arrays = _load(metric_fixtures, "depth_mono")
  differs = 0
  for config_name, config in fx["configs"].items():
    info = fx["expected"][config_name].get("_info_not_peer_output")
    if not info:
      continue
    with jax.enable_x64(True):
      m = metrics.depth_metrics(jnp.asarray(arrays["pred"], jnp.float64),
                                jnp.asarray(arrays["gt"], jnp.float64), "median",
                                **_depth_kwargs(config))
    for i, frame in enumerate(info):
      close(float(m["scale"][i]), frame["torch_lower_median_ratio"], rtol=1e-12)
      differs += abs(frame["numpy_median_ratio"] / frame["torch_lower_median_ratio"] - 1) > 1e-9
  assert differs, "no frame tells the two median conventions apart"


def test_depth_padded_frames_count_zero_times(metric_fixtures):
  # Dataset aggregation over batches: padded frames (NaN predictions, flagged by the mask) and
  # the batch split change nothing on the valid-pixel-weighted dataset value. Both batches keep
  # the fixture's shape, so the float32 executable of test_depth_vs_pi3 is reused.
  fx, arrays = _load(metric_fixtures, "depth_mono")
  config_name, config = next(iter(fx["configs"].items()))
  expected = fx["expected"][config_name]["median"]["dataset_average_float64"]
  pred, gt = arrays["pred"], arrays["gt"]
  mask = np.arange(len(pred)) > 0
  garbage = np.full_like(pred, np.nan)
  stats = []
  for batch_pred, batch_mask in ((np.where(mask[:, None, None], pred, garbage), mask),
                                 (np.concatenate([pred[:1], garbage[1:]]), ~mask)):
    batch_gt = np.where(batch_mask[:, None, None], gt, gt[::-1])
    m = metrics.depth_metrics(batch_pred, batch_gt, "median", **_depth_kwargs(config))
    stats.append(metrics.depth_stats(m, mask=batch_mask))
  got = metrics.summarize(metrics.merge(*stats))
  for key, want in expected.items():
    close(got[key], want, rtol=1e-5, atol=1 / int(np.sum(gt > 0)), err_msg=key)  # float32 row


def test_depth_unit_without_valid_pixels(metric_fixtures):
  # README 1.4: every metric is 0 when no pixel is valid (here: all GT beyond max_depth), and
  # such a frame has weight 0 in the dataset value.
  _, arrays = _load(metric_fixtures, "depth_mono")
  pred, gt = arrays["pred"], arrays["gt"].copy()
  gt[-1] = np.where(gt[-1] > 0, 1e4, 0)
  for mode in metrics.DEPTH_MODES:
    m = metrics.depth_metrics(pred, gt, mode)
    assert m["valid_pixels"][-1] == 0
    for k, v in m.items():
      if k not in ("scale", "shift"):
        assert v[-1] == 0, f"{mode}: {k}"
    kept = metrics.depth_metrics(pred[:-1], gt[:-1], mode)
    with_empty = metrics.summarize(metrics.depth_stats(m))
    for k, v in metrics.summarize(metrics.depth_stats(kept)).items():
      close(with_empty[k], v, rtol=1e-12, err_msg=f"{mode}: {k}")


def test_depth_bad_input():
  with pytest.raises(ValueError, match=r"pred \(2, 4, 4\) and gt \(2, 4, 5\)"):
    metrics.depth_metrics(np.ones((2, 4, 4)), np.ones((2, 4, 5)))
  with pytest.raises(ValueError, match="mode must be one of"):
    metrics.depth_metrics(np.ones((2, 4, 4)), np.ones((2, 4, 4)), "lstsq")
  with pytest.raises(ValueError, match="pooled_ndim=4"):
    metrics.depth_metrics(np.ones((2, 4, 4)), np.ones((2, 4, 4)), pooled_ndim=4)


def test_depth_half_precision_or_integer_prediction_scores_as_float32(metric_fixtures):
  # A prediction file may hold float16 depth (evaluate refuses integer files; a direct caller may
  # pass integers): it is scored as its values in float32, not with float16 sums (which overflow)
  # or a dtype clash in the Adam fit.
  _, arrays = _load(metric_fixtures, "depth_mono")
  pred, gt = arrays["pred"], arrays["gt"]
  for dtype in (np.float16, np.int32):
    low = pred.astype(dtype)
    for mode in metrics.DEPTH_MODES:
      got = metrics.depth_metrics(low, gt, mode)
      want = metrics.depth_metrics(low.astype(np.float32), gt, mode)
      for k in want:
        close(got[k], want[k], rtol=1e-6, err_msg=f"{dtype.__name__} {mode}: {k}")
    got, want = (metrics.kitti_eigen_metrics(p, gt) for p in (low, low.astype(np.float32)))
    for k in want:
      close(got[k], want[k], rtol=1e-6, err_msg=f"{dtype.__name__} eigen: {k}")


# --------------------------------------------------------------------------------------------------
# KITTI Eigen (monodepth2)


@pytest.mark.parametrize("dtype", DTYPES)
def test_kitti_eigen_vs_monodepth2(metric_fixtures, dtype):
  fx, arrays = _load(metric_fixtures, "depth_kitti_eigen")
  c = fx["constants"]
  assert (metrics.EIGEN_MIN_DEPTH, metrics.EIGEN_MAX_DEPTH) == (c["MIN_DEPTH"], c["MAX_DEPTH"])
  assert list(metrics.EIGEN_CROP) == c["eigen_crop_fractions"]
  rtol = 1e-9 if dtype == "float64" else 1e-5  # README 7, KITTI Eigen row
  variants = {"median_scaling": True, "no_scaling": False}
  assert set(fx["expected"]) <= set(variants), f"unknown variants {set(fx['expected'])}"
  with _x64(dtype):
    pred, gt = (jnp.asarray(arrays[k], DTYPES[dtype]) for k in ("pred", "gt"))
    for variant, expected in fx["expected"].items():
      m = metrics.kitti_eigen_metrics(pred, gt, median_scaling=variants[variant])
      rows = _unit_rows(m)
      assert len(rows) == len(expected["per_image_float64"]) == len(pred)
      for i, (got, want, info) in enumerate(zip(rows, expected["per_image_float64"],
                                                expected["per_image_info"])):
        where = f"{dtype} {variant}[{i}]"
        (r0, r1), (c0, c1) = metrics.eigen_crop(*gt.shape[-2:])
        assert [[r0, r1], [c0, c1]] == [info["crop_rows"], info["crop_cols"]], where
        assert got["valid_pixels"] == info["valid_pixels"], where
        if info["median_ratio"] is not None:
          close(got["scale"], info["median_ratio"], rtol=rtol, err_msg=where)
        delta_atol = 0.0 if dtype == "float64" else 1 / info["valid_pixels"]
        _check_depth_row(got, want, rtol, delta_atol, 0.0, where)
      mean = metrics.summarize(metrics.depth_stats(m, weighted=False))
      delta_atol = 0.0 if dtype == "float64" else 1 / min(r["valid_pixels"] for r in rows)
      _check_depth_row(mean, expected[f"mean_over_images_{dtype}"], rtol, delta_atol, 0.0,
                       f"{dtype} {variant} mean over images")


# --------------------------------------------------------------------------------------------------
# Multi-view point clouds (Pi3 mv_recon + Open3D)

RECON_RTOL = 1e-7  # README 7, full protocol in float64 (the host pipeline is always float64)


def _recon_key(peer_key):
  """'Acc-mean' / 'NC-med' / 'acc' / 'nc1_med' -> acc_mean / nc_median / acc_mean / nc1_median."""
  name, _, stat = peer_key.lower().replace("-", "_").partition("_")
  return f"{name}_{'median' if stat == 'med' else 'mean'}"


def _icp_threshold(variant, expected):
  if expected["icp"] is None:
    return None
  m = re.search(r"icp(\d+(?:\.\d+)?)", variant)
  assert m, f"mv_recon variant {variant!r}: ICP without a threshold in its name"
  return float(m.group(1))


def test_reconstruction_vs_pi3(metric_fixtures):
  fx, arrays = _load(metric_fixtures, "mv_recon")
  pred, gt, mask = arrays["pred_pts"], arrays["gt_pts"], arrays["valid_mask"]
  assert int(mask.sum()) == fx["expected"]["n_valid_points"]
  src, dst = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
  protocols = {v: e for v, e in fx["expected"].items() if isinstance(e, dict) and "metrics" in e}
  assert protocols, "no protocol variants in mv_recon.json"
  final = {}  # threshold -> (final predicted cloud, its normals, GT normals)
  for variant, expected in protocols.items():
    c, r, t = metrics.umeyama(src, dst)
    u = expected["umeyama"]
    close(c, u["c"], rtol=RECON_RTOL, err_msg=variant)
    close(r, u["R"], atol=RECON_RTOL, err_msg=variant)
    close(t, u["t"], atol=RECON_RTOL, err_msg=variant)
    aligned = c * src @ r.T + t
    threshold = _icp_threshold(variant, expected)
    T = np.eye(4)
    if threshold is not None:
      T, fitness, rmse = metrics.icp_point_to_point(aligned, dst, threshold)
      close(fitness, expected["icp"]["fitness"], rtol=1e-12, err_msg=variant)  # a count ratio
      close(rmse, expected["icp"]["inlier_rmse"], rtol=RECON_RTOL, err_msg=variant)
    close(T, expected["icp_transformation"], atol=RECON_RTOL, err_msg=variant)
    aligned = aligned @ T[:3, :3].T + T[:3, 3]
    pn, gn = metrics.estimate_normals(aligned), metrics.estimate_normals(dst)
    got = metrics.accuracy_completion(aligned, dst, pn, gn)
    for key, want in expected["metrics"].items():
      close(got[_recon_key(key)], want, rtol=RECON_RTOL, err_msg=f"{variant}: {key}")
    # The one-call protocol is exactly these steps.
    assert metrics.reconstruction_metrics(pred, gt, mask, icp_threshold=threshold) == got
    final[threshold] = aligned, pn, gn

  # Stored intermediates (<prefix>_final_pred, ...): our clouds, and normals up to sign.
  prefixes = [k[:-len("_final_pred")] for k in arrays if k.endswith("_final_pred")]
  for prefix in prefixes:
    m = re.fullmatch(r"icp(\d+(?:\.\d+)?)", prefix)
    key = None if prefix == "noicp" else float(m.group(1)) if m else "?"
    assert key in final, f"stored clouds {prefix!r} match no protocol variant"
    aligned, pn, gn = final[key]
    close(aligned, arrays[f"{prefix}_final_pred"], atol=1e-10, err_msg=prefix)
    close(dst, arrays[f"{prefix}_final_gt"], atol=0, err_msg=prefix)
    for ours, stored in ((pn, f"{prefix}_pred_normals"), (gn, f"{prefix}_gt_normals")):
      dots = np.abs(np.sum(ours * arrays[stored], -1))
      assert dots.min() > 1 - 1e-9, f"{stored}: min |dot| {dots.min()}"

  # accuracy_completion alone on the stored clouds and Open3D normals.
  for variant, expected in fx["expected"].items():
    m = re.fullmatch(r"raw_on_stored_(.+)_clouds_and_normals", variant)
    if not m:
      continue
    p = m.group(1)
    got = metrics.accuracy_completion(arrays[f"{p}_final_pred"], arrays[f"{p}_final_gt"],
                                      arrays[f"{p}_pred_normals"], arrays[f"{p}_gt_normals"])
    for key, want in expected.items():
      close(got[_recon_key(key)], want, rtol=1e-10, err_msg=f"{variant}: {key}")  # README 7


def test_reconstruction_is_similarity_invariant(metric_fixtures):
  # Moving the prediction by any Sim(3) changes nothing: Umeyama undoes it before ICP.
  _, arrays = _load(metric_fixtures, "mv_recon")
  pred, gt, mask = arrays["pred_pts"].astype(np.float64), arrays["gt_pts"], arrays["valid_mask"]
  base = metrics.reconstruction_metrics(pred, gt, mask, icp_threshold=None)
  q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
  q *= np.sign(np.linalg.det(q))
  moved = metrics.reconstruction_metrics(0.3 * pred @ q.T + [5.0, -2.0, 1.0], gt, mask,
                                         icp_threshold=None)
  for k, v in base.items():
    close(moved[k], v, rtol=1e-8, err_msg=k)
  with pytest.raises(ValueError, match="no valid point"):
    metrics.reconstruction_metrics(pred, gt, np.zeros_like(mask))


def test_reconstruction_of_a_non_finite_or_collapsed_prediction_is_nan(metric_fixtures):
  # A nan or inf point (numpy's SVD and scipy's k-d tree raise on them) or a cloud collapsed to
  # one point under Sim(3) (scale 0 / 0) gives nan for its row, as a nan depth does, not an error
  # that ends the whole evaluation; the other rows of the scene are scored as alone.
  _, arrays = _load(metric_fixtures, "mv_recon")
  pred, gt, mask = arrays["pred_pts"].astype(np.float64), arrays["gt_pts"], arrays["valid_mask"]
  first = tuple(np.argwhere(mask)[0])
  broken = {}
  for bad in (np.nan, np.inf):
    broken[f"{bad}"] = pred.copy()
    broken[f"{bad}"][first] = bad
  collapsed = np.broadcast_to(pred[first], pred.shape)
  rows = {**{k: (v, True) for k, v in broken.items()},
          "collapsed, Sim(3)": (collapsed, True), "good": (pred, True)}
  got = metrics.scene_reconstruction_metrics(rows, gt, mask, icp_threshold=None)
  for row in rows:
    if row != "good":
      assert set(got[row]) == set(metrics.RECONSTRUCTION_KEYS), row
      assert all(np.isnan(v) for v in got[row].values()), row
  alone = metrics.reconstruction_metrics(pred, gt, mask, icp_threshold=None)
  assert got["good"] == alone
  rigid = metrics.reconstruction_metrics(collapsed, gt, mask, icp_threshold=None, with_scale=False)
  assert all(np.isfinite(v) for v in rigid.values())  # rigidly a point is a cloud that scores


def test_the_rows_of_a_scene_share_the_ground_truth_and_score_as_alone(metric_fixtures):
  _, arrays = _load(metric_fixtures, "mv_recon")
  pred, gt, mask = arrays["pred_pts"].astype(np.float64), arrays["gt_pts"], arrays["valid_mask"]
  rows = {"sim3": (pred, True), "rigid": (1.1 * pred, False), "noisy": (
      pred + 0.01 * np.random.default_rng(1).normal(size=pred.shape), True)}
  got = metrics.scene_reconstruction_metrics(rows, gt, mask)
  assert list(got) == list(rows)
  for row, (points, with_scale) in rows.items():
    assert got[row] == metrics.reconstruction_metrics(points, gt, mask, with_scale=with_scale), row
  with pytest.raises(ValueError, match=r"pred \(2, 3\)"):
    metrics.scene_reconstruction_metrics({"a": (pred, True), "b": (np.zeros((2, 3)), True)}, gt,
                                         mask)


def test_a_scene_memo_shares_the_ground_truth_and_the_rows_measured(metric_fixtures, monkeypatch):
  """Two calls on one scene with a memo (the pointcloud and ablation protocols of a batch): the
  ground truth's normals once, a row both name measured once, every row as alone."""
  _, arrays = _load(metric_fixtures, "mv_recon")
  pred, gt, mask = arrays["pred_pts"].astype(np.float64), arrays["gt_pts"], arrays["valid_mask"]
  alone = {name: metrics.reconstruction_metrics(points, gt, mask, with_scale=False)
           for name, points in (("ours", pred), ("other", 0.9 * pred), ("third", 1.2 * pred))}
  normals = []
  real = metrics.estimate_normals
  monkeypatch.setattr(metrics, "estimate_normals", lambda x, *a: (normals.append(len(x)),
                                                                  real(x, *a))[1])
  memo = {}
  first = metrics.scene_reconstruction_metrics(
      {"ours": (pred, False), "other": (0.9 * pred, False)}, gt, mask, memo=memo)
  second = metrics.scene_reconstruction_metrics(
      {"third": (1.2 * pred, False), "ours": (pred, False)}, gt, mask, memo=memo)
  assert list(second) == ["third", "ours"] and second["ours"] is first["ours"]
  assert len(normals) == 4  # the ground truth's, then one per row measured: ours, other, third
  for name, got in {**first, **second}.items():
    assert got == alone[name], name
  both = metrics.batch_reconstruction_metrics([({"ours": (pred, False)}, gt, mask)] * 2,
                                              memos=[memo, {}])
  assert both[0]["ours"] is first["ours"] and both[1]["ours"] == alone["ours"]
  other = mask.copy()
  other.flat[np.flatnonzero(mask)[0]] = False  # one valid point fewer: another scene
  with pytest.raises(ValueError, match="the memo is another scene's"):
    metrics.scene_reconstruction_metrics({"ours": (pred, False)}, gt, other, memo=memo)
  with pytest.raises(ValueError, match="1 memos for 2 scenes"):
    metrics.batch_reconstruction_metrics([({"ours": (pred, False)}, gt, mask)] * 2, memos=[memo])


# --------------------------------------------------------------------------------------------------
# Relative pose (Pi3 relpose)


def _relpose_key(peer_key):
  m = re.fullmatch(r"(Racc|Tacc|Auc)_(\d+)", peer_key)
  assert m, f"unknown relpose metric {peer_key!r}"
  ours = {"Racc": "rra", "Tacc": "rta", "Auc": "auc"}[m.group(1)]
  return f"{ours}@{m.group(2)}", int(m.group(2))


@pytest.mark.parametrize("dtype", DTYPES)
def test_relpose_vs_pi3(metric_fixtures, dtype):
  fx, arrays = _load(metric_fixtures, "relpose")
  expected = fx["expected"]["float64"]
  # The peer takes world-to-camera poses; ours are camera-to-world (docs/conventions.md).
  pred, gt = (np.linalg.inv(arrays[k]) for k in ("pred_w2c", "gt_w2c"))
  keys = {k: _relpose_key(k) for k in expected["metrics"]}
  with _x64(dtype):
    pred, gt = jnp.asarray(pred, DTYPES[dtype]), jnp.asarray(gt, DTYPES[dtype])
    rot, trans = metrics.relative_pose_errors(pred, gt)
    # README 7: atol 1e-8 deg in float64, 1e-3 deg in float32 (the peer's own is 5e-4 off).
    atol = 1e-8 if dtype == "float64" else 1e-3
    close(rot, expected["rel_rot_err_deg"], atol=atol)
    close(trans, expected["rel_trans_angle_deg"], atol=atol)
    thresholds = sorted({tau for _, tau in keys.values()})
    got = metrics.summarize(metrics.relpose_stats(pred[None], gt[None], thresholds=thresholds))
  # Counts are exact (every error is >= 2e-3 deg from a bin edge); the AUC's per-pair bin
  # fractions are rounded to the dtype.
  for peer_key, (ours, _) in keys.items():
    close(100 * got[ours], expected["metrics"][peer_key], rtol=1e-12 if dtype == "float64"
          else 1e-6, err_msg=peer_key)
  close(got["rot_error_mean"], np.mean(expected["rel_rot_err_deg"]), atol=atol)


def test_pose_auc_weight_is_the_histogram_auc():
  # README 5: Auc = mean(cumsum(histogram(e, bins 0..tau) / n)), numpy's last bin closed and
  # errors above tau dropped. Errors on the edges, at tau itself and beyond it.
  tau = 5
  e = np.array([0.0, 0.5, 1.0, 2.0, 2.999, 4.0, 4.5, 5.0, 5.0001, 30.0])
  hist, _ = np.histogram(e, bins=np.arange(tau + 1))
  want = np.mean(np.cumsum(hist / len(e)))
  with jax.enable_x64(True):
    close(float(metrics.pose_auc_weight(jnp.asarray(e), tau).mean()), want, rtol=1e-15)


def test_relpose_masks_equal_dropping(metric_fixtures):
  # A masked view equals a deleted one; a padded sample counts zero times.
  _, arrays = _load(metric_fixtures, "relpose")
  pred, gt = (np.linalg.inv(arrays[k]).astype(np.float32) for k in ("pred_w2c", "gt_w2c"))
  n = len(pred)
  keep = np.arange(n) != n // 2
  garbage = np.full_like(pred, np.nan)
  masked = metrics.relpose_stats(np.stack([pred, garbage]), np.stack([gt, gt]),
                                 view_mask=np.stack([keep, keep]),
                                 sample_mask=np.array([True, False]))
  dropped = metrics.relpose_stats(pred[keep][None], gt[keep][None])
  for k, v in metrics.summarize(dropped).items():
    close(metrics.summarize(masked)[k], v, rtol=1e-12, err_msg=k)
  with pytest.raises(ValueError, match="positive integer threshold"):
    metrics.pose_auc_weight(jnp.zeros(3), 2.5)
  with pytest.raises(ValueError, match=r"\(\.\.\., N, 4, 4\)"):
    metrics.relative_pose_errors(pred[:, :3], gt[:, :3])


# --------------------------------------------------------------------------------------------------
# Localisation (no peer: errors known by construction)


def _true_poses(rng, b):
  return np.stack([rng.uniform(-50, 50, b), rng.uniform(-50, 50, b),
                   rng.uniform(-np.pi, np.pi, b)], -1)


def _moved(rng, true):
  """Estimates moved u along the true heading, v to its left, yaw turned by d; their errors."""
  b = len(true)
  u, v, d = rng.uniform(-8, 8, b), rng.uniform(-8, 8, b), rng.uniform(-179, 179, b)
  est = np.empty_like(true)
  for i, (x, y, yaw) in enumerate(true):
    cam = geo.level_camera_to_world((x, y), 1.5, yaw)  # the axes of docs/conventions.md
    forward, left = cam[:2, 2], -cam[:2, 0]
    # The estimated yaw may leave (-pi, pi]: the error must wrap.
    est[i, :2] = (x, y) + u[i] * forward + v[i] * left
    est[i, 2] = yaw + np.radians(d[i]) + 2 * np.pi * (i % 3 - 1)
  errors = {"position": np.hypot(u, v), "lateral": np.abs(v), "longitudinal": np.abs(u),
            "yaw": np.abs(d)}
  return est.astype(np.float32), errors


def test_localisation_errors_by_construction():
  rng = np.random.default_rng(1)
  true = _true_poses(rng, 64)
  pred, want = _moved(rng, true)
  got = metrics.localisation_errors(pred, true.astype(np.float32))
  for k, v in want.items():
    # float32 poses of up to 50 m and 4 pi rad: a few ulps of those.
    close(got[k], v, atol=2e-3 if k == "yaw" else 2e-5, err_msg=k)


def test_localisation_yaw_wraps_to_0_180():
  deg = lambda *a: np.radians(np.array(a, np.float64))
  with jax.enable_x64(True):
    pred = np.stack([np.zeros(5), np.zeros(5), deg(179, 0, 90, -170, 45 + 720)], -1)
    true = np.stack([np.zeros(5), np.zeros(5), deg(-179, 360, -90, 170, 45)], -1)
    close(metrics.localisation_errors(pred, true)["yaw"], [2, 0, 180, 20, 0], atol=1e-9)


def test_localisation_lateral_longitudinal_follow_the_heading():
  # 3 m ahead and 1 m to the left of a camera looking north (+y): longitudinal 3, lateral 1,
  # whichever way the offset vector points in the satellite frame.
  true = np.array([[10.0, 20.0, np.pi / 2], [10.0, 20.0, -np.pi / 2]], np.float32)
  pred = np.array([[9.0, 23.0, np.pi / 2], [11.0, 17.0, -np.pi / 2]], np.float32)
  got = metrics.localisation_errors(pred, true)
  close(got["longitudinal"], [3, 3], atol=1e-5)
  close(got["lateral"], [1, 1], atol=1e-5)
  with pytest.raises(ValueError, match=r"\(\.\.\., 3\) poses"):
    metrics.localisation_errors(pred[:, :2], true[:, :2])


def test_localisation_stats_batches_padding_and_jit():
  rng = np.random.default_rng(2)
  b, batch = 37, 8
  true = _true_poses(rng, b)
  (pred, want), (prior, want_start) = _moved(rng, true), _moved(rng, true)
  true = true.astype(np.float32)
  step = jax.jit(metrics.localisation_stats)
  acc = {}
  for start in range(0, b, batch):
    sl = slice(start, start + batch)
    n = len(true[sl])
    pad = lambda x: np.concatenate([x[sl], np.full((batch - n, 3), np.nan, np.float32)])
    mask = np.arange(batch) < n
    acc = metrics.merge(acc, jax.device_get(step(pad(pred), pad(true), pad(prior), mask)))
  got = metrics.summarize(acc)
  expected_keys = set()
  for prefix, errors in (("", want), ("start_", want_start)):
    for q, e in errors.items():
      unit = "deg" if q == "yaw" else "m"
      atol = 2e-3 if q == "yaw" else 2e-5
      close(got[f"{prefix}{q}_mean"], np.mean(e), atol=atol, err_msg=q)
      close(got[f"{prefix}{q}_median"], np.median(e), atol=atol, err_msg=q)
      expected_keys |= {f"{prefix}{q}_mean", f"{prefix}{q}_median"}
      for r in (1, 3, 5):
        key = f"{prefix}{q}_within_{r}{unit}"
        near = np.abs(e - r) < atol  # a float32 error this close to r may fall either side
        close(got[key], np.mean(e < r), atol=np.mean(near) + 1e-12, err_msg=key)
        expected_keys.add(key)
  assert set(got) == expected_keys
  assert isinstance(acc["position_median"], metrics.Median)
  assert acc["position_median"].values.size == b


# --------------------------------------------------------------------------------------------------
# Aggregation


def test_merge_and_summarize():
  a = {"x": metrics.masked_mean(np.array([1.0, 2.0, np.nan]), np.array([True, True, False])),
       "m": metrics.Median(np.array([5.0, np.inf, 1.0]), np.array([True, False, True]))}
  b = {"x": metrics.masked_mean(np.array([6.0]), weights=np.array([2.0])),
       "m": metrics.Median(np.array([2.0]), np.array([True]))}
  got = metrics.summarize(metrics.merge({}, a, b))
  assert got == {"x": (1 + 2 + 2 * 6) / 4, "m": 2.0}
  empty = {"x": metrics.masked_mean(np.ones(2), np.zeros(2, bool)),
           "m": metrics.Median(np.ones(2), np.zeros(2, bool))}
  assert all(np.isnan(v) for v in metrics.summarize(empty).values())
  with pytest.raises(ValueError, match=r"different keys: \['m'\]"):
    metrics.merge(a, {"x": b["x"]})
  with pytest.raises(ValueError, match="'x' must be a Mean or a Median"):
    metrics.merge(a, {"x": b["m"], "m": b["m"]})
  with pytest.raises(ValueError, match=r"values \(2,\) but mask \(3,\)"):
    metrics.merge({"m": metrics.Median(np.ones(2), np.ones(3, bool))})
