"""Evaluation metrics of the paper's tables, as pure functions, with exact aggregation.

* Depth (Tables 1-2): `depth_metrics` (Pi3's `depth_evaluation`: five alignment modes, per frame
  or one alignment per video sequence), what the protocols score (docs/evaluation.md); and
  `kitti_eigen_metrics` (monodepth2's Eigen protocol: crop, median scaling, per-image means), for
  setting a result beside numbers published under it. No protocol uses it.
* Multi-view point clouds (Table 3): `umeyama`, `icp_point_to_point`, `estimate_normals`,
  `accuracy_completion`, composed by `reconstruction_metrics` (Pi3's mv_recon protocol;
  `scene_reconstruction_metrics` for several predictions of one scene,
  `batch_reconstruction_metrics` for several scenes at once).
* Relative pose: `relative_pose_errors`, `relpose_stats` (RRA / RTA / AUC).
* Localisation (Tables 4-5): `localisation_errors`, `localisation_stats`.

Depth, relative pose and localisation are jnp (batched, jit-able); the point-cloud protocol is
numpy/scipy on the host, float64, since ICP is sequential and needs a k-d tree.

Aggregation. A metric over a dataset is kept as `Stats`, a dict name -> `Mean` or `Median`:
a `Mean` is a (total, count) pair and merges by adding both; a `Median` keeps its per-sample
values and merges by concatenating them. Batches, devices and hosts therefore combine exactly:

  acc = {}
  for batch in batches:
    acc = metrics.merge(acc, jax.device_get(eval_step(params, batch)))  # -> Stats
  result = metrics.summarize(acc)  # -> {name: float}

Padded samples (`sample_mask` False) count zero times. Pass stats that hold the whole global
batch (e.g. after `multihost_utils.process_allgather`), or merge the hosts' accumulators.
Means: every depth metric (`depth_stats`: weighted by valid pixels, or per image), every point-cloud
metric (`sample_stats`: per scene, medians within a scene included), every relative-pose metric
(per view pair), and the localisation means and recalls (per sample). Medians across samples:
the localisation medians and the depth tables' scale error.

Conventions follow the peers' code as described in `tests/fixtures/metrics/README.md`.
"""

import concurrent.futures
import functools
import math
import os
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from satjax import geometry


# --------------------------------------------------------------------------------------------------
# Aggregation


class Mean(NamedTuple):
  """A mean kept as its parts, sum(total) / sum(count), so that it merges exactly."""
  total: Any  # (...) weighted values, zero where not counted
  count: Any  # (...) their weights (1 per counted item, 0 for padding)


class Median(NamedTuple):
  """A median kept as the values themselves: medians do not merge from parts."""
  values: Any  # (B,) one value per sample
  mask: Any  # (B,) bool, the samples that count


Stats = Mapping[str, Union[Mean, Median]]


def masked_mean(values, mask=None, weights=None) -> Mean:
  """A `Mean` of `values` (...) over `mask` (broadcastable, default all) with optional weights."""
  values = jnp.asarray(values)
  if not jnp.issubdtype(values.dtype, jnp.floating):
    values = values.astype(jnp.float32)
  w = jnp.ones_like(values) if weights is None else jnp.asarray(weights, values.dtype)
  w = jnp.broadcast_to(w, values.shape)
  if mask is not None:
    w = jnp.where(jnp.broadcast_to(mask, values.shape), w, 0)
  # where, not w * values: a padded value may be nan or inf.
  return Mean(jnp.where(w != 0, w * values, 0), w)


def sample_stats(values: Mapping[str, Any], sample_mask=None) -> dict:
  """Per-sample (or one scene's scalar) values, each counted once: the dataset mean over samples."""
  return {k: masked_mean(v, sample_mask) for k, v in values.items()}


def merge(*stats: Stats) -> dict:
  """Combine stats of batches (or accumulators) into one, on the host in float64.

  Means add their totals and counts; Medians keep the values of their counted samples. An empty
  dict is the identity, so `acc = merge(acc, batch_stats)` starts from `acc = {}`.
  """
  stats = [s for s in stats if s]
  if not stats:
    return {}
  keys = set(stats[0])
  for s in stats[1:]:
    if set(s) != keys:
      raise ValueError(f"merge: stats with different keys: {sorted(keys ^ set(s))}")
  out = {}
  for k in stats[0]:
    items = [s[k] for s in stats]
    kind = type(items[0])
    if any(type(i) is not kind for i in items) or kind not in (Mean, Median):
      raise ValueError(f"merge: {k!r} must be a Mean or a Median in every stats, got "
                       f"{sorted({type(i).__name__ for i in items})}")
    if kind is Mean:
      out[k] = Mean(sum(np.sum(np.asarray(i.total, np.float64)) for i in items),
                    sum(np.sum(np.asarray(i.count, np.float64)) for i in items))
    else:
      kept = []
      for i in items:
        v, m = np.asarray(i.values, np.float64), np.asarray(i.mask, bool)
        if v.shape != m.shape:
          raise ValueError(f"merge: Median {k!r} has values {v.shape} but mask {m.shape}")
        kept.append(v[m])
      values = np.concatenate(kept)
      out[k] = Median(values, np.ones(values.shape, bool))
  return out


def summarize(stats: Stats) -> dict:
  """{name: float}: Means give total / count, Medians numpy's median; nan when nothing counted."""
  out = {}
  for k, s in merge(stats).items():
    if isinstance(s, Mean):
      out[k] = float(s.total / s.count) if s.count > 0 else math.nan
    else:
      out[k] = float(np.median(s.values)) if s.values.size else math.nan
  return out


# --------------------------------------------------------------------------------------------------
# Depth (Pi3's depth_evaluation)

DEPTH_MODES = ("median", "irls_scale", "lstsq_scale_shift", "lad2_scale_shift_adam", "metric")
DELTA_THRESHOLDS = {"delta_1.0": 1.0, "delta_1.25": 1.25, "delta_1.25^2": 1.25 ** 2,
                    "delta_1.25^3": 1.25 ** 3}


def _sorted_valid(x, valid):
  """x sorted with the invalid entries (as +inf) last, and the valid count."""
  return jnp.sort(jnp.where(valid, x, jnp.inf)), valid.sum()


def lower_median(x, valid):
  """torch.median of x[valid] (P,): the lower middle value for an even count; 0 when empty."""
  xs, n = _sorted_valid(x, valid)
  return jnp.where(n > 0, xs[jnp.maximum((n - 1) // 2, 0)], 0)


def numpy_median(x, valid):
  """np.median of x[valid] (P,): the mean of the two middle values for an even count."""
  xs, n = _sorted_valid(x, valid)
  lo, hi = xs[jnp.maximum((n - 1) // 2, 0)], xs[jnp.maximum(n // 2, 0)]
  return jnp.where(n > 0, (lo + hi) / 2, 0)


def _masked_sum(x, valid):
  return jnp.sum(jnp.where(valid, x, 0))


def _irls_scale(p, g, valid):
  """Pi3's `align_with_scale`: 10 Weiszfeld steps on the L1 scale from mean(g) / mean(p)."""
  s = _masked_sum(g, valid) / _masked_sum(p, valid)
  for _ in range(10):
    w = 1 / (jnp.abs(s * p - g) + 1e-8)
    s = _masked_sum(w * p * g, valid) / _masked_sum(w * p * p, valid)
  return jnp.maximum(s, 1e-3)


def _lstsq_scale_shift(p, g, valid):
  """Unweighted least squares g ~ s p + t, from centred sums."""
  n = jnp.maximum(valid.sum(), 1)
  dp, dg = p - _masked_sum(p, valid) / n, g - _masked_sum(g, valid) / n
  s = _masked_sum(dp * dg, valid) / _masked_sum(dp * dp, valid)
  # mean(g - s p), not mean(g) - s mean(p): no float32 cancellation of two large means.
  return s, _masked_sum(g - s * p, valid) / n


def _adam_l1_scale_shift(p, g, valid, s0, lr, max_iters=1000, tol=1e-6):
  """Pi3's `align_with_lad2`: torch Adam on sum |s p + t - g| from (s0, 0).

  Stops after the step of the first iteration whose loss (before its step) is within `tol` of the
  previous iteration's loss. The gradient of |r| at r = 0 is 0, as in torch.
  """
  b1, b2, eps = 0.9, 0.999, 1e-8
  p = jnp.where(valid, p, 0)  # invalid pixels get r = 0, so sign 0: no gradient, no loss

  def body(state):
    k, x, m, v, prev, _ = state  # x = (s, t)
    r = jnp.where(valid, x[0] * p + x[1] - g, 0)
    loss = jnp.sum(jnp.abs(r))
    sign = jnp.sign(r)
    grad = jnp.stack([jnp.sum(sign * p), jnp.sum(sign)])
    m = m + (1 - b1) * (grad - m)  # torch's lerp
    v = b2 * v + (1 - b2) * grad * grad
    step = (k + 1).astype(x.dtype)
    denom = jnp.sqrt(v) / jnp.sqrt(1 - b2 ** step) + eps
    x = x - lr / (1 - b1 ** step) * m / denom
    return k + 1, x, m, v, loss, (k > 0) & (jnp.abs(prev - loss) < tol)

  def cond(state):
    k, *_, done = state
    return (k < max_iters) & ~done

  zeros = jnp.zeros(2, p.dtype)
  x0 = jnp.stack([s0, jnp.zeros_like(s0)])
  state = (jnp.int32(0), x0, zeros, zeros, jnp.zeros((), p.dtype), jnp.bool_(False))
  _, x, *_ = jax.lax.while_loop(cond, body, state)
  return x[0], x[1]


def depth_alignment(pred, gt, valid, mode: str, adam_lr=1e-4):
  """The (scale, shift) that aligns pred to gt over `valid` (all (P,)) in one of DEPTH_MODES."""
  one, zero = jnp.ones((), pred.dtype), jnp.zeros((), pred.dtype)
  if mode == "metric":
    return one, zero
  if mode == "median":
    return lower_median(gt, valid) / lower_median(pred, valid), zero
  if mode == "irls_scale":
    return _irls_scale(pred, gt, valid), zero
  if mode == "lstsq_scale_shift":
    return _lstsq_scale_shift(pred, gt, valid)
  if mode == "lad2_scale_shift_adam":
    s0 = lower_median(gt, valid) / lower_median(pred, valid)
    return _adam_l1_scale_shift(pred, gt, valid, s0, adam_lr)
  raise ValueError(f"depth mode must be one of {DEPTH_MODES}, got {mode!r}")


def _error_metrics(p, g, valid, min_pred):
  """AbsRel, SqRel, RMSE, then log RMSE and the deltas on p clamped to >= min_pred; 0 if empty."""
  n = jnp.maximum(valid.sum(), 1)
  mean = lambda x: _masked_sum(x, valid) / n
  g = jnp.where(valid, g, 1)  # keep invalid pixels finite
  out = {"abs_rel": mean(jnp.abs(p - g) / g), "sq_rel": mean((p - g) ** 2 / g),
         "rmse": jnp.sqrt(mean((p - g) ** 2))}
  p = jnp.maximum(jnp.where(valid, p, 1), min_pred)
  out["log_rmse"] = jnp.sqrt(mean((jnp.log(p) - jnp.log(g)) ** 2))
  ratio = jnp.maximum(p / g, g / p)
  for name, x in DELTA_THRESHOLDS.items():
    out[name] = mean((ratio < x).astype(p.dtype))
  return out


def _depth_unit(pred, gt, max_depth, post_clip_max, adam_lr, mode_index):
  """depth_metrics of one alignment unit, pred and gt flattened to (P,)."""
  valid = (gt > 0) & (gt < max_depth)
  # One executable for every mode: the mode is a traced branch index, not a static argument.
  branches = [lambda p, g, v, lr, m=m: depth_alignment(p, g, v, m, lr) for m in DEPTH_MODES]
  s, t = jax.lax.switch(mode_index, branches, pred, gt, valid, adam_lr)
  p = jnp.minimum(s * pred + t, post_clip_max)
  out = _error_metrics(p, gt, valid, 1e-5)
  out.update(valid_pixels=valid.sum(), scale=s, shift=t)
  return out


@jax.jit
def _depth_batch(pred, gt, max_depth, post_clip_max, adam_lr, mode_index):
  return jax.vmap(_depth_unit, (0, 0, None, None, None, None))(
      pred, gt, max_depth, post_clip_max, adam_lr, mode_index)


def _depth_pair(name, pred, gt, pooled_ndim):
  """pred and gt checked and cast to one float dtype of at least float32: a float16 (or integer)
  prediction would otherwise set the dtype of every sum (a float16 one overflows at 65504)."""
  pred, gt = jnp.asarray(pred), jnp.asarray(gt)
  if pred.shape != gt.shape:
    raise ValueError(f"{name}: pred {pred.shape} and gt {gt.shape} must have the same shape")
  if not 1 <= pooled_ndim <= pred.ndim:
    raise ValueError(f"{name}: pooled_ndim={pooled_ndim} needs 1..{pred.ndim} for {pred.shape}")
  dtype = jnp.promote_types(jnp.result_type(pred, gt), jnp.float32)
  return pred.astype(dtype), gt.astype(dtype)


def depth_metrics(pred, gt, mode: str = "median", *, max_depth: Optional[float] = 80.0,
                  post_clip_max: Optional[float] = None, adam_lr: float = 1e-4,
                  pooled_ndim: int = 2) -> dict:
  """Pi3's depth metrics: valid set, alignment, post-clip, errors, one alignment per unit.

  Valid pixels have 0 < gt < max_depth (gt > 0 alone when max_depth is None; padding and the
  readers' -1 are invalid). The trailing `pooled_ndim` axes form one unit that gets one alignment
  and pooled metrics: 2 for per-frame depth (H, W), 3 for video depth, one alignment per sequence
  (N, H, W). Leading axes are a batch. Pi3's per-dataset settings: sintel max_depth=70 and
  post_clip_max=70, bonn max_depth=70, kitti and nyu-v2 max_depth=None (nyu-v2 adam_lr=1e-3).

  Modes (Pi3's command-line names in brackets): 'median' (monodepth invariant=scale):
  median(g) / median(p) with torch's lower median; 'irls_scale' (monodepth median-scale, videodepth
  scale): 10 IRLS steps towards the L1 scale, clamped to >= 1e-3; 'lstsq_scale_shift': least
  squares g ~ s p + t; 'lad2_scale_shift_adam' (videodepth scale&shift): L1 scale and shift by Adam
  with lr `adam_lr`, from the median scale; 'metric': none.

  Args:
    pred: (*batch, *pooled) predicted depth at the GT resolution.
    gt: the same shape, ground-truth depth in metres.

  Returns:
    {abs_rel, sq_rel, rmse, log_rmse, delta_1.0, delta_1.25, delta_1.25^2, delta_1.25^3,
    valid_pixels, scale, shift}, each (*batch). Deltas are fractions (delta_1.0 is the peer's
    extra "< 1", almost always 0); every metric is 0 for a unit without a valid pixel.
  """
  pred, gt = _depth_pair("depth_metrics", pred, gt, pooled_ndim)
  if mode not in DEPTH_MODES:
    raise ValueError(f"depth_metrics: mode must be one of {DEPTH_MODES}, got {mode!r}")
  batch = pred.shape[:pred.ndim - pooled_ndim]
  flat = lambda x: x.reshape(math.prod(batch), -1)  # (B, P)
  as_bound = lambda x: jnp.asarray(jnp.inf if x is None else x, pred.dtype)
  out = _depth_batch(flat(pred), flat(gt), as_bound(max_depth), as_bound(post_clip_max),
                     jnp.asarray(adam_lr, pred.dtype), DEPTH_MODES.index(mode))
  return {k: v.reshape(batch) for k, v in out.items()}


def depth_stats(metrics: Mapping[str, Any], mask=None, weighted: bool = True) -> dict:
  """Means of `depth_metrics` / `kitti_eigen_metrics` output over units (frames or sequences).

  weighted=True is Pi3's dataset value, the mean weighted by valid pixels (not a pooled-pixel
  RMSE); weighted=False is monodepth2's plain mean over images, of those with a valid pixel.
  `mask` (broadcastable to the metrics' shape, e.g. sample_mask[:, None] & view_mask) drops
  padding.
  """
  n = jnp.asarray(metrics["valid_pixels"])
  w = n if weighted else (n > 0)
  return {k: masked_mean(v, mask, w) for k, v in metrics.items()
          if k not in ("valid_pixels", "scale", "shift")}


# --------------------------------------------------------------------------------------------------
# KITTI Eigen protocol (monodepth2's evaluate_depth.py)

EIGEN_MIN_DEPTH, EIGEN_MAX_DEPTH = 1e-3, 80.0
EIGEN_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)  # rows, then columns, of H and W


def eigen_crop(height: int, width: int):
  """((row0, row1), (col0, col1)): the Garg/Eigen crop, truncated to int as monodepth2 does."""
  r0, r1, c0, c1 = np.array(EIGEN_CROP) * np.array([height, height, width, width])
  return (int(r0), int(r1)), (int(c0), int(c1))


def _kitti_unit(pred, gt, crop, median_scaling):
  valid = (gt > EIGEN_MIN_DEPTH) & (gt < EIGEN_MAX_DEPTH) & crop
  scale = numpy_median(gt, valid) / numpy_median(pred, valid) if median_scaling else 1.0
  p = jnp.clip(pred * scale, EIGEN_MIN_DEPTH, EIGEN_MAX_DEPTH)
  out = _error_metrics(p, gt, valid, EIGEN_MIN_DEPTH)  # the clamp above makes the log one a no-op
  del out["delta_1.0"]
  out.update(valid_pixels=valid.sum(), scale=jnp.asarray(scale, pred.dtype))
  return out


@functools.partial(jax.jit, static_argnames="median_scaling")
def kitti_eigen_metrics(pred, gt, median_scaling: bool = True) -> dict:
  """monodepth2's KITTI Eigen-split depth metrics, per image.

  Valid pixels: 1e-3 < gt < 80 inside the Eigen crop. With `median_scaling` the prediction is
  scaled by np.median(gt) / np.median(pred) (mean of the two middle values); then it is clamped
  to [1e-3, 80]. The dataset value is the plain mean over images: `depth_stats(m, weighted=False)`.

  Args:
    pred: (*batch, H, W) predicted depth at the GT resolution.
    gt: the same shape, sparse ground-truth depth, 0 = missing.

  Returns:
    {abs_rel, sq_rel, rmse, log_rmse, delta_1.25, delta_1.25^2, delta_1.25^3, valid_pixels,
    scale}, each (*batch); zeros for an image without a valid pixel.
  """
  pred, gt = _depth_pair("kitti_eigen_metrics", pred, gt, 2)
  h, w = pred.shape[-2:]
  (r0, r1), (c0, c1) = eigen_crop(h, w)
  crop = np.zeros((h, w), bool)
  crop[r0:r1, c0:c1] = True
  batch = pred.shape[:-2]
  unit = functools.partial(_kitti_unit, crop=crop.reshape(-1), median_scaling=median_scaling)
  out = jax.vmap(unit)(pred.reshape(-1, h * w), gt.reshape(-1, h * w))
  return {k: v.reshape(batch) for k, v in out.items()}


# --------------------------------------------------------------------------------------------------
# Multi-view point clouds (Pi3's mv_recon protocol; numpy float64 on the host)


def _check_cloud(name, x):
  x = np.asarray(x, np.float64)
  if x.ndim != 2 or x.shape[1] != 3:
    raise ValueError(f"{name} must be a (P, 3) point cloud, got {x.shape}")
  return x


def umeyama(src, dst, with_scale: bool = True):
  """The similarity dst ~ c R src + t of least squares (Umeyama 1991), (P, 3) each.

  Returns (c, R (3, 3), t (3,)); c = 1 without scale (Kabsch, as Open3D's point-to-point ICP).
  """
  src, dst = _check_cloud("umeyama src", src), _check_cloud("umeyama dst", dst)
  if src.shape != dst.shape or len(src) == 0:
    raise ValueError(f"umeyama needs equal, non-empty clouds, got {src.shape} and {dst.shape}")
  mu_s, mu_d = src.mean(0), dst.mean(0)
  xs, xd = src - mu_s, dst - mu_d
  u, d, vt = np.linalg.svd(xd.T @ xs / len(src))  # cross-covariance (3, 3)
  flip = np.diag([1.0, 1.0, -1.0 if np.linalg.det(u) * np.linalg.det(vt) < 0 else 1.0])
  r = u @ flip @ vt
  c = np.trace(np.diag(d) @ flip) / np.mean(np.sum(xs ** 2, 1)) if with_scale else 1.0
  return c, r, mu_d - c * r @ mu_s


def _correspondences(tree, points, threshold):
  d, j = tree.query(points, distance_upper_bound=threshold)
  keep = d < threshold
  return np.flatnonzero(keep), j[keep], d[keep]


def icp_point_to_point(source, target, threshold: float, max_iterations: int = 30,
                       tol: float = 1e-6, target_tree: cKDTree | None = None):
  """Rigid point-to-point ICP as Open3D's `registration_icp` from the identity.

  Each iteration pairs every source point with its nearest target point when closer than
  `threshold`, fits a Kabsch rigid transform to the pairs and left-multiplies it into the
  result (moving the source). It stops after `max_iterations`, or when both fitness (#pairs /
  #source) and inlier RMSE change by less than `tol` (absolute, despite Open3D's "relative").

  target_tree: the target's k-d tree, when the caller has it already.

  Returns:
    (T (4, 4) source -> target, fitness, inlier_rmse) of the final pairs.
  """
  src, dst = _check_cloud("icp source", source), _check_cloud("icp target", target)
  tree = cKDTree(dst) if target_tree is None else target_tree

  def evaluate(points):
    i, j, d = _correspondences(tree, points, threshold)
    rmse = float(np.sqrt(np.mean(d ** 2))) if len(d) else 0.0
    return i, j, len(d) / len(points), rmse

  T = np.eye(4)
  i, j, fitness, rmse = evaluate(src)
  for _ in range(max_iterations):
    update = np.eye(4)
    if len(i):
      _, r, t = umeyama(src[i], dst[j], with_scale=False)
      update[:3, :3], update[:3, 3] = r, t
    T = update @ T
    src = src @ update[:3, :3].T + update[:3, 3]
    previous = fitness, rmse
    i, j, fitness, rmse = evaluate(src)
    if abs(previous[0] - fitness) < tol and abs(previous[1] - rmse) < tol:
      break
  return T, fitness, rmse


def estimate_normals(points, k: int = 30, tree: cKDTree | None = None):
  """Open3D's default `estimate_normals`: the least-variance direction of the k nearest points.

  The neighbourhood counts the point itself; normals are unit, unoriented (arbitrary sign),
  and (0, 0, 1) for clouds of fewer than 3 points. (P, 3) -> (P, 3); `tree`: the points' k-d
  tree, when the caller has it already.
  """
  x = _check_cloud("estimate_normals points", points)
  if len(x) < 3:
    return np.tile([0.0, 0.0, 1.0], (len(x), 1))
  tree = cKDTree(x) if tree is None else tree
  _, idx = tree.query(x, k=min(k, len(x)))
  nbrs = x[idx]  # (P, k, 3)
  centred = nbrs - nbrs.mean(1, keepdims=True)
  _, vecs = np.linalg.eigh(np.einsum("pki,pkj->pij", centred, centred))  # ascending eigenvalues
  return vecs[:, :, 0]


def accuracy_completion(pred, gt, pred_normals, gt_normals, gt_tree: cKDTree | None = None
                        ) -> dict:
  """Accuracy (pred -> nearest GT), Completion (GT -> nearest pred) and normal consistency.

  Distances are Euclidean, in GT units; nc1 = |n_pred . n_gt(nearest GT)| per predicted point,
  nc2 = |n_gt . n_pred(nearest pred)| per GT point, and nc = (nc1 + nc2) / 2 for mean and median
  alike. Medians are numpy's (mean of the two middle values).

  gt_tree: gt's k-d tree, when the caller has it already.

  Returns:
    {acc, comp, nc1, nc2, nc} each with _mean and _median, as floats.
  """
  pred, gt = _check_cloud("pred", pred), _check_cloud("gt", gt)
  pn, gn = _check_cloud("pred_normals", pred_normals), _check_cloud("gt_normals", gt_normals)
  if pn.shape != pred.shape or gn.shape != gt.shape:
    raise ValueError(f"normals {pn.shape}, {gn.shape} must match clouds {pred.shape}, {gt.shape}")
  acc, to_gt = (cKDTree(gt) if gt_tree is None else gt_tree).query(pred)
  comp, to_pred = cKDTree(pred).query(gt)
  nc1 = np.abs(np.sum(pn * gn[to_gt], -1))
  nc2 = np.abs(np.sum(gn * pn[to_pred], -1))
  out = {}
  for name, x in (("acc", acc), ("comp", comp), ("nc1", nc1), ("nc2", nc2)):
    out[f"{name}_mean"], out[f"{name}_median"] = float(np.mean(x)), float(np.median(x))
  for stat in ("mean", "median"):
    out[f"nc_{stat}"] = (out[f"nc1_{stat}"] + out[f"nc2_{stat}"]) / 2
  return out


RECONSTRUCTION_KEYS = tuple(f"{m}_{s}" for m in ("acc", "comp", "nc1", "nc2", "nc")
                            for s in ("mean", "median"))  # accuracy_completion's


def reconstruction_metrics(pred_points, gt_points, mask, icp_threshold: Optional[float] = 0.1,
                           normals_k: int = 30, with_scale: bool = True) -> dict:
  """Pi3's multi-view reconstruction metrics of one scene.

  Umeyama Sim(3) of the valid predicted points onto the GT, then (unless icp_threshold is None)
  point-to-point ICP with that correspondence distance (0.1; DTU: 100), normals from the k
  nearest neighbours of each cloud, then `accuracy_completion`. No downsampling, no filtering.
  The dataset value is the plain mean over scenes: `sample_stats(reconstruction_metrics(...))`.

  Args:
    pred_points: (N, H, W, 3) predicted point maps in one frame (any scale).
    gt_points: (N, H, W, 3) ground-truth point maps.
    mask: (N, H, W) bool, valid GT points (Pi3: GT depth > 1e-4).
    with_scale: False aligns rigidly (Umeyama without its scale): for predictions that are metric,
      whose scale error must show ("Pred" rows); True is Pi3's Sim(3) ("GT scale" rows).

  Returns:
    `accuracy_completion`'s dict; nan in every key when the aligned prediction is not finite (a
    non-finite point, or a cloud collapsed to one point, which Sim(3) scales by 0 / 0).
  """
  return scene_reconstruction_metrics({"": (pred_points, with_scale)}, gt_points, mask,
                                      icp_threshold, normals_k)[""]


def scene_reconstruction_metrics(rows: Mapping[str, tuple[Any, bool]], gt_points, mask,
                                 icp_threshold: Optional[float] = 0.1, normals_k: int = 30,
                                 memo: Optional[dict] = None) -> dict[str, dict]:
  """`reconstruction_metrics` of several predictions of one scene, {row: (pred_points,
  with_scale)} -> {row: its dict}: the ground truth's k-d tree and normals, the same for every
  row, are computed once.

  memo: a dict kept for this scene (these gt_points, mask, icp_threshold and normals_k) across
  calls, so that callers measuring other rows of the same scene share its ground truth's tree and
  normals, and a row whose name it has already measured is taken from it, not measured again.
  """
  gt, mask = np.asarray(gt_points), np.asarray(mask, bool)
  for pred in (np.asarray(p) for p, _ in rows.values()):
    if pred.shape != gt.shape or pred.shape[-1:] != (3,) or mask.shape != pred.shape[:-1]:
      raise ValueError(f"reconstruction_metrics: pred {pred.shape} and gt {gt.shape} must be "
                       f"(..., 3) and mask {mask.shape} their leading shape")
  if not mask.any():
    raise ValueError("reconstruction_metrics: the mask has no valid point")
  memo = {} if memo is None else memo
  if "target" not in memo:
    dst = gt[mask].astype(np.float64)  # (P, 3), row-major
    tree = cKDTree(dst)
    memo.update(scene=(gt, mask), target=(dst, tree, estimate_normals(dst, normals_k, tree)))
  elif not all(np.array_equal(a, b) for a, b in zip(memo["scene"], (gt, mask))):
    raise ValueError("scene_reconstruction_metrics: the memo is another scene's (its gt_points or "
                     "mask differ)")
  dst, tree, gt_normals = memo["target"]
  done = memo.setdefault("rows", {})
  for row, (pred, with_scale) in rows.items():
    if row in done:
      continue
    src = np.asarray(pred)[mask].astype(np.float64)
    if np.isfinite(src).all():  # numpy's SVD raises on a nan, the k-d tree on an inf
      with np.errstate(invalid="ignore", divide="ignore"):
        c, r, t = umeyama(src, dst, with_scale)
        src = c * src @ r.T + t
    if not np.isfinite(src).all():
      done[row] = dict.fromkeys(RECONSTRUCTION_KEYS, math.nan)
      continue
    if icp_threshold is not None:
      T, _, _ = icp_point_to_point(src, dst, icp_threshold, target_tree=tree)
      src = src @ T[:3, :3].T + T[:3, 3]
    done[row] = accuracy_completion(src, dst, estimate_normals(src, normals_k), gt_normals, tree)
  return {row: done[row] for row in rows}


def batch_reconstruction_metrics(scenes: Sequence[tuple[Mapping[str, tuple[Any, bool]], Any, Any]],
                                 icp_threshold: Optional[float] = 0.1, normals_k: int = 30,
                                 memos: Optional[Sequence[dict]] = None) -> list[dict[str, dict]]:
  """`scene_reconstruction_metrics` of every (rows, gt_points, mask) of `scenes`, in order, the
  scenes in threads: scipy's k-d tree queries and numpy's linear algebra release the GIL. One
  thread per scene up to the cores this process may use; each holds its scene's neighbourhoods,
  (P, k, 3) float64 twice (0.5 GB at 5 x 224x336 points). memos: one `memo` per scene."""
  memos = [None] * len(scenes) if memos is None else memos
  if len(memos) != len(scenes):
    raise ValueError(f"batch_reconstruction_metrics: {len(memos)} memos for {len(scenes)} scenes")
  run = lambda scene, memo: scene_reconstruction_metrics(*scene, icp_threshold, normals_k, memo)
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  threads = max(1, min(len(scenes), cores or 1))
  with concurrent.futures.ThreadPoolExecutor(threads) as pool:
    return list(pool.map(run, scenes, memos))


# --------------------------------------------------------------------------------------------------
# Relative pose (Pi3's relpose protocol)


@jax.jit
def relative_pose_errors(pred_cam_to_world, gt_cam_to_world):
  """Rotation and translation-direction errors of every view pair, in degrees.

  Pairs (i, j), i < j, in torch.combinations order; the relative pose is camera i in camera j's
  frame (E_j E_i^-1 in world-to-camera terms). The rotation error is the geodesic angle between
  the relative rotations, the translation error the angle between the relative translations'
  lines (sign ignored, in [0, 90]; 90 when one is zero). Both are computed with atan2, accurate
  near 0, and keep the peer's floors (sin^2 of half the angle, resp. of the angle, >= 1e-15).
  Invariant to the scale and the world frame of either trajectory.

  Args:
    pred_cam_to_world: (..., N, 4, 4).
    gt_cam_to_world: (..., N, 4, 4).

  Returns:
    (rot_deg, trans_deg), each (..., N (N - 1) / 2).
  """
  pred, gt = jnp.asarray(pred_cam_to_world), jnp.asarray(gt_cam_to_world)
  if pred.shape != gt.shape or pred.shape[-2:] != (4, 4) or pred.ndim < 3:
    raise ValueError(f"relative_pose_errors needs poses (..., N, 4, 4) of one shape, got "
                     f"{pred.shape} and {gt.shape}")
  i, j = np.triu_indices(pred.shape[-3], k=1)

  def relative(T):  # (..., P, 4, 4): camera i -> camera j
    return geometry.invert_pose(T[..., j, :, :]) @ T[..., i, :, :]

  rp, rg = relative(pred), relative(gt)
  m = jnp.swapaxes(rg[..., :3, :3], -1, -2) @ rp[..., :3, :3]  # (..., P, 3, 3)
  cos = (jnp.trace(m, axis1=-2, axis2=-1) - 1) / 2
  skew = jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1]], -1)  # 2 sin(angle) axis
  rot = jnp.arctan2(jnp.linalg.norm(skew, axis=-1) / 2, cos)
  # The peer: arccos(1 - 2 max(1 - (q1.q2)^2, 1e-15)), with 1 - (q1.q2)^2 = sin^2(rot / 2).
  floor = lambda x: jnp.arccos(jnp.asarray(x, rot.dtype))  # x rounded to the dtype first
  rot = jnp.where(jnp.sin(rot / 2) ** 2 < 1e-15, floor(1 - 2e-15), rot)

  tp, tg = rp[..., :3, 3], rg[..., :3, 3]
  norm_p, norm_g = jnp.linalg.norm(tp, axis=-1), jnp.linalg.norm(tg, axis=-1)
  sin = jnp.linalg.norm(jnp.cross(tp, tg), axis=-1)
  trans = jnp.arctan2(sin, jnp.abs(jnp.sum(tp * tg, -1)))
  # The peer: arccos(sqrt(1 - max(1 - cos^2, 1e-15))) of the unit vectors, 90 deg for a zero one.
  trans = jnp.where(jnp.sin(trans) ** 2 < 1e-15, floor(np.sqrt(1 - 1e-15)), trans)
  trans = jnp.where((norm_p > 0) & (norm_g > 0), trans, jnp.pi / 2)
  return jnp.degrees(rot), jnp.degrees(trans)


def pose_auc_weight(max_err_deg, threshold: int):
  """A pair's share of the peer's AUC@threshold: mean over the integer bins k = 1..threshold of
  [0 <= err < k] (the last bin closed), so that AUC = the mean of this over pairs."""
  if int(threshold) != threshold or threshold < 1:
    raise ValueError(f"pose AUC needs a positive integer threshold (degree bins), got {threshold}")
  e = max_err_deg[..., None]
  k = jnp.arange(1, threshold + 1, dtype=e.dtype)
  inside = (e >= 0) & ((e < k) | ((k == threshold) & (e <= k)))
  return inside.astype(e.dtype).mean(-1)


def relpose_stats(pred_cam_to_world, gt_cam_to_world, view_mask=None, sample_mask=None,
                  thresholds: Sequence[int] = (5, 15, 30)) -> dict:
  """Relative-pose Means over all valid view pairs of all samples (the peer pools pairs).

  Keys: rot_error_mean, trans_error_mean (degrees) and, per threshold tau, rra@tau and rta@tau
  (fraction of pairs with error < tau) and auc@tau (the peer's histogram AUC), as fractions.

  Args:
    pred_cam_to_world: (B, N, 4, 4), e.g. the model's relative or metric camera poses.
    gt_cam_to_world: (B, N, 4, 4).
    view_mask: optional (B, N) bool; a pair counts when both views are real.
    sample_mask: optional (B,) bool.
  """
  return _relpose_stats(pred_cam_to_world, gt_cam_to_world, view_mask, sample_mask,
                        tuple(thresholds))


@functools.partial(jax.jit, static_argnums=4)
def _relpose_stats(pred, gt, view_mask, sample_mask, thresholds):
  pred, gt = jnp.asarray(pred), jnp.asarray(gt)
  if pred.ndim != 4:
    raise ValueError(f"relpose_stats needs (B, N, 4, 4) poses, got {pred.shape}")
  b, n = pred.shape[:2]
  rot, trans = relative_pose_errors(pred, gt)  # (B, P)
  i, j = np.triu_indices(n, k=1)
  vm = jnp.ones((b, n), bool) if view_mask is None else jnp.asarray(view_mask, bool)
  mask = vm[:, i] & vm[:, j]
  if sample_mask is not None:
    mask = mask & jnp.asarray(sample_mask, bool)[:, None]
  worst = jnp.maximum(rot, trans)
  out = {"rot_error_mean": masked_mean(rot, mask), "trans_error_mean": masked_mean(trans, mask)}
  for tau in thresholds:
    out[f"rra@{tau}"] = masked_mean((rot < tau).astype(rot.dtype), mask)
    out[f"rta@{tau}"] = masked_mean((trans < tau).astype(rot.dtype), mask)
    out[f"auc@{tau}"] = masked_mean(pose_auc_weight(worst, tau), mask)
  return out


# --------------------------------------------------------------------------------------------------
# Localisation


@jax.jit
def localisation_errors(pred, true) -> dict:
  """Position and heading errors of (x, y, yaw) poses in the satellite frame (metres, radians).

  The offset d = pred_xy - true_xy is split by projection on the true heading's unit vectors:
  longitudinal = |d . (cos yaw, sin yaw)| (along the optical axis), lateral =
  |d . (-sin yaw, cos yaw)| (to the left), so position^2 = lateral^2 + longitudinal^2.
  The yaw error is the wrapped difference in [0, 180] degrees.

  Args:
    pred: (..., 3) estimated (x, y, yaw).
    true: (..., 3) true (x, y, yaw).

  Returns:
    {position, lateral, longitudinal} in metres and {yaw} in degrees, each (...).
  """
  pred, true = jnp.asarray(pred), jnp.asarray(true)
  if pred.shape != true.shape or pred.shape[-1:] != (3,):
    raise ValueError(f"localisation_errors needs (..., 3) poses (x, y, yaw) of one shape, got "
                     f"{pred.shape} and {true.shape}")
  dx, dy = pred[..., 0] - true[..., 0], pred[..., 1] - true[..., 1]
  c, s = jnp.cos(true[..., 2]), jnp.sin(true[..., 2])
  dyaw = pred[..., 2] - true[..., 2]
  return {"position": jnp.hypot(dx, dy), "lateral": jnp.abs(-s * dx + c * dy),
          "longitudinal": jnp.abs(c * dx + s * dy),
          "yaw": jnp.degrees(jnp.abs(jnp.arctan2(jnp.sin(dyaw), jnp.cos(dyaw))))}


def localisation_stats(pred, true, prior=None, sample_mask=None,
                       recall_m: Sequence[float] = (1, 3, 5),
                       recall_deg: Sequence[float] = (1, 3, 5)) -> dict:
  """Localisation stats of a batch, for the prediction and (with `prior`) the start pose.

  For each error q of `localisation_errors` (position, lateral, longitudinal in m; yaw in deg):
  `q_mean` and the recalls `q_within_{r}m` / `yaw_within_{r}deg` (fraction with error < r) are
  Means; `q_median` is a Median. The prior's ("start") keys carry the prefix `start_`.

  Args:
    pred, true, prior: (B, 3) (x, y, yaw): estimate, truth (`gps_true`), prior (`gps_noisy`).
    sample_mask: optional (B,) bool.
  """
  return _localisation_stats(pred, true, prior, sample_mask, tuple(recall_m), tuple(recall_deg))


@functools.partial(jax.jit, static_argnums=(4, 5))
def _localisation_stats(pred, true, prior, sample_mask, recall_m, recall_deg):
  true = jnp.asarray(true)
  mask = jnp.ones(true.shape[:1], bool) if sample_mask is None else jnp.asarray(sample_mask, bool)
  if true.ndim != 2 or mask.shape != true.shape[:1]:
    raise ValueError(f"localisation_stats needs (B, 3) poses and a (B,) sample_mask, got "
                     f"{true.shape} and {mask.shape}")
  out = {}
  for prefix, estimate in (("", pred), ("start_", prior)):
    if estimate is None:
      continue
    for q, err in localisation_errors(estimate, true).items():
      unit, radii = ("deg", recall_deg) if q == "yaw" else ("m", recall_m)
      out[f"{prefix}{q}_mean"] = masked_mean(err, mask)
      out[f"{prefix}{q}_median"] = Median(err, mask)
      for r in radii:
        out[f"{prefix}{q}_within_{r:g}{unit}"] = masked_mean((err < r).astype(err.dtype), mask)
  return out
