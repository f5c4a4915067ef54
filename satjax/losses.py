"""Training losses of the metric model (paper: "Training Objectives and Supervision").

Pure jnp functions, jit-able, no parameters:

* `beta_hat`: the exact L1-optimal scale argmin_b sum w |y - b x| (a lower weighted median).
* `scale_loss`: (beta - beta_hat)^2 / (beta_hat^2 + sigma).
* `geodesic_angle` / `rotation_loss`: the angle of R1^T R2, with finite gradients at 0 and pi.
* `huber` / `translation_loss`: torch `huber_loss` semantics on beta_hat * T_t + C_t - P_t.
* `triplet_loss`: Boosting's soft-margin triplet over a correlation map (distance or similarity).
* `pi3_loss`: Pi3's own training loss (points, normals, relative cameras, and with the confidence
  logits its confidence term), with padded views masked.

The objective (`satjax.objective`) combines them into the training loss. The reference values and
their conventions are in the metric fixtures (tests/fixtures/metrics/README.md, section 6).
"""

import math
from typing import Optional

import jax
import jax.numpy as jnp
import optax

from satjax import geometry


# --------------------------------------------------------------------------------------------------
# Scale


def beta_hat(pred: jnp.ndarray, gt: jnp.ndarray, weights: Optional[jnp.ndarray] = None,
             mask: Optional[jnp.ndarray] = None) -> jnp.ndarray:
  """The exact L1-optimal scale b* = argmin_b sum_i w_i sum_c |gt_ic - b pred_ic| of one scene.

  The objective is convex and piecewise linear in b with breakpoints gt/pred, so the optimum is the
  *lower* weighted median of the per-coordinate ratios gt_ic / pred_ic with weights w_i |pred_ic|
  (the smallest ratio whose cumulative weight reaches half the total). Coordinates with pred = 0
  add a constant to the objective and are ignored. This is the convention of Pi3's
  `align_points_scale` and of the fixture's brute force.

  Found by bisection over the ratios' order-preserving integer keys, one weight sum per bit,
  instead of a sort (XLA:CPU's sort of the synthetic batch's 8 x 150k ratios took a quarter of its
  train step; bench/beta_hat.py). The answer is checked with double-float sums (`_sum2`, ~1e-13
  relative) and found again with them where the float32 sums were wrong, so it is the breakpoint
  itself, not a neighbour that rounding would pick where the cumulative weight meets half within
  1e-7 (a float32 running sum after a sort, as in Pi3, can); it is always one of the ratios.

  Pass points in the camera frame (Pi3's local points or the reference camera's frame), so that
  the result does not depend on the predicted satellite offset C. Batch with `jax.vmap`.

  Args:
    pred: (..., 3) predicted (scale-free) points X.
    gt: (..., 3) ground-truth metric points in the same frame.
    weights: optional (...) non-negative per-point weights (default 1).
    mask: optional (...) boolean validity per point (default all valid).

  Returns:
    A scalar; 0 when no coordinate has positive weight.
  """
  if pred.shape != gt.shape or pred.shape[-1:] != (3,):
    raise ValueError(f"beta_hat needs pred and gt of the same shape (..., 3), got {pred.shape} "
                     f"and {gt.shape}")
  lead = pred.shape[:-1]
  for name, a in (("weights", weights), ("mask", mask)):
    if a is not None and a.shape != lead:
      raise ValueError(f"beta_hat: {name} must have shape {lead}, got {a.shape}")
  dtype = jnp.promote_types(jnp.result_type(pred, gt), jnp.float32)
  w = jnp.ones(lead, dtype) if weights is None else weights.astype(dtype)
  if mask is not None:
    w = jnp.where(mask, w, 0)
  x, y = pred.reshape(-1).astype(dtype), gt.reshape(-1).astype(dtype)  # (P*3,)
  w = jnp.broadcast_to(w[..., None], pred.shape).reshape(-1) * jnp.abs(x)  # (P*3,)
  valid = w > 0  # also drops x == 0
  w = jax.lax.stop_gradient(jnp.where(valid, w, 0))  # the weights choose; the ratio is the value
  # y/x directly: multiplying both by sign(x) as Pi3 does gives the same ratio. NaN sorts last.
  ratio = y / jnp.where(valid, x, 1)
  ratio = jnp.where(jnp.isnan(ratio), jnp.inf, ratio)
  key = _order_key(jax.lax.stop_gradient(ratio))  # (P*3,) ints in the order of the ratios
  info = jnp.iinfo(key.dtype)
  half = 0.5 * jnp.sum(w)
  total = _sum2(w)
  reached_fast = lambda k: jnp.sum(jnp.where(key <= k, w, 0)) >= half  # float32: may round over

  def reached(k):  # does the weight of the ratios up to key k reach half the total?
    below = _sum2(jnp.where(key <= k, w, 0))
    return (below[0] - 0.5 * total[0]) + (below[1] - 0.5 * total[1]) >= 0

  def halve(bounds, reaches):  # the answer stays in [lo, hi]
    lo, hi = bounds
    mid = (lo >> 1) + (hi >> 1) + (lo & hi & 1)  # floor((lo + hi) / 2) without overflow
    ok = reaches(mid)
    return jnp.where(ok, lo, mid + 1), jnp.where(ok, mid, hi)

  # Bisect with plain sums, check the answer with exact ones, bisect again exactly where it fails
  # (a near-tie at half; never in most batches, so the second loop runs no iteration).
  bounds = (jnp.min(jnp.where(valid, key, info.max)), jnp.max(jnp.where(valid, key, info.min)))
  _, guess = jax.lax.fori_loop(0, info.bits, lambda _, b: halve(b, reached_fast), bounds)
  right = reached(guess) & ~reached(guess - 1)  # (guess - 1 wrapping round reads as not right)
  bounds = jax.tree.map(lambda g, b: jnp.where(right, g, b), (guess, guess), bounds)
  _, found = jax.lax.while_loop(lambda b: b[0] < b[1], lambda b: halve(b, reached), bounds)
  value = jnp.max(jnp.where(valid & (key == found), ratio, -jnp.inf))  # that ratio, differentiable
  return jnp.where(total[0] > 0, value, jnp.zeros((), dtype))


def _sum2(a: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
  """The sum of a 1-D array as an unevaluated (high, low) pair: Knuth's TwoSum in the reduction."""
  def add(x, y):
    s = x[0] + y[0]
    t = s - x[0]
    low = (x[0] - (s - t)) + (y[0] - t) + x[1] + y[1]
    high = s + low
    return high, low - (high - s)
  zero = jnp.zeros((), a.dtype)
  return jax.lax.reduce((a, jnp.zeros_like(a)), (zero, zero), add, (0,))


def _order_key(a: jnp.ndarray) -> jnp.ndarray:
  """Floats as signed integers of their width in the same order (-0 just below +0)."""
  bits = jax.lax.bitcast_convert_type(a, {4: jnp.int32, 8: jnp.int64}[jnp.dtype(a.dtype).itemsize])
  # A negative float's bits grow with its magnitude: flip all but the sign to reverse them.
  return jnp.where(bits < 0, bits ^ jnp.iinfo(bits.dtype).max, bits)


def scale_loss(beta: jnp.ndarray, beta_hat: jnp.ndarray, sigma: float = 1e-6) -> jnp.ndarray:
  """(beta - beta_hat)^2 / (beta_hat^2 + sigma), elementwise.

  sigma > 0 keeps the loss and its gradient finite at beta_hat = 0 (then it is beta^2 / sigma).
  """
  if sigma <= 0:
    raise ValueError(f"scale_loss needs sigma > 0 to guard beta_hat = 0, got {sigma}")
  return (beta - beta_hat) ** 2 / (beta_hat ** 2 + sigma)


# --------------------------------------------------------------------------------------------------
# Rotation


def _check_rot(name: str, r1: jnp.ndarray, r2: jnp.ndarray):
  if r1.shape[-2:] != (3, 3) or r2.shape[-2:] != (3, 3):
    raise ValueError(f"{name} needs (..., 3, 3) rotations, got {r1.shape} and {r2.shape}")


def _relative_cos_sin(r1: jnp.ndarray, r2: jnp.ndarray):
  """cos and sin of the angle of R1^T R2; sin from its skew part, with a gradient of 0 at 0."""
  m = jnp.swapaxes(r1, -1, -2) @ r2  # (..., 3, 3)
  cos = (jnp.trace(m, axis1=-2, axis2=-1) - 1) / 2  # (...,)
  skew = jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1]], axis=-1)  # (..., 3) = 2 sin(theta) axis
  sq = jnp.sum(skew ** 2, axis=-1)
  # Double where: the gradient of sqrt at 0 would be inf and turn into nan.
  sin = jnp.where(sq > 0, 0.5 * jnp.sqrt(jnp.where(sq > 0, sq, 1)), 0)
  return cos, sin


def geodesic_angle(r1: jnp.ndarray, r2: jnp.ndarray) -> jnp.ndarray:
  """The geodesic angle arccos((tr(R1^T R2) - 1) / 2) in radians, (..., 3, 3) x2 -> (...).

  Computed as atan2(sin, cos) with sin from the skew part of R1^T R2: the same value as the
  clipped arccos for rotation matrices, but accurate near 0 and pi (arccos loses half the digits
  there) and with finite gradients at both ends, where d arccos / d cos is infinite. At exactly
  0 and pi the gradient is 0 (the angle has a kink at 0 and a maximum at pi).
  """
  _check_rot("geodesic_angle", r1, r2)
  cos, sin = _relative_cos_sin(r1, r2)
  return jnp.arctan2(sin, cos)


def geodesic_angle_clamped(r1: jnp.ndarray, r2: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
  """Pi3's training form arccos(clip(cos, -1 + eps, 1 - eps)), (..., 3, 3) x2 -> (...).

  Kept for parity with Pi3's camera loss: it is biased (sqrt(2 eps) rad at identity, capped
  below pi), and its gradient is 0 wherever the clamp is active.
  """
  _check_rot("geodesic_angle_clamped", r1, r2)
  m = jnp.swapaxes(r1, -1, -2) @ r2
  cos = (jnp.trace(m, axis1=-2, axis2=-1) - 1) / 2
  return jnp.arccos(jnp.clip(cos, -1 + eps, 1 - eps))


def rotation_loss(c_r: jnp.ndarray, t_r: jnp.ndarray, p_r: jnp.ndarray) -> jnp.ndarray:
  """L_rot = angle((C_r T_r)^T P_r) per view.

  Args:
    c_r: (B, 3, 3) predicted rotation of the offset C (camera 0 -> satellite frame).
    t_r: (B, N, 3, 3) rotations of Pi3's poses relative to view 0 (camera i -> camera 0).
    p_r: (B, N, 3, 3) ground-truth camera-to-satellite rotations.

  Returns:
    (B, N) angles in radians.
  """
  return geodesic_angle(c_r[:, None] @ t_r, p_r)


# --------------------------------------------------------------------------------------------------
# Translation


def huber(residual: jnp.ndarray, delta: float = 1.0, reduction: str = "mean") -> jnp.ndarray:
  """torch.nn.functional.huber_loss of a residual (pred - target).

  Per element 0.5 r^2 if |r| < delta, else delta (|r| - delta / 2); `reduction` is 'mean',
  'sum' or 'none'. (smooth_l1 with beta = delta is this divided by delta.)
  """
  a = jnp.abs(residual)
  per = jnp.where(a < delta, 0.5 * residual ** 2, delta * (a - 0.5 * delta))
  if reduction == "mean":
    return per.mean()
  if reduction == "sum":
    return per.sum()
  if reduction == "none":
    return per
  raise ValueError(f"huber: reduction must be 'mean', 'sum' or 'none', got {reduction!r}")


def translation_loss(t_t: jnp.ndarray, c_t: jnp.ndarray, beta_hat: jnp.ndarray, p_t: jnp.ndarray,
                     delta: float = 1.0, c_r: Optional[jnp.ndarray] = None) -> jnp.ndarray:
  """L_trans = Huber(beta_hat T_t + C_t - P_t), the mean over coordinates, per view.

  The ground-truth scale beta_hat replaces the predicted beta, as in the paper, so the pose is
  learned apart from the scale. With `c_r` the scaled translation is rotated first,
  C_r (beta_hat T_t) + C_t, which is the rigid composition of C with the camera pose; the
  paper's eq. (1) leaves C_r out, which only agrees when T_t = 0 or C_r = I.

  Args:
    t_t: (B, N, 3) translations of Pi3's poses relative to view 0 (scale-free).
    c_t: (B, 3) predicted offset translation in satellite-frame metres.
    beta_hat: (B,) the L1-optimal scale.
    p_t: (B, N, 3) ground-truth camera positions in the satellite frame.
    delta: the Huber threshold in metres.
    c_r: optional (B, 3, 3) offset rotation.

  Returns:
    (B, N) losses.
  """
  scaled = beta_hat[:, None, None] * t_t  # (B, N, 3)
  if c_r is not None:
    scaled = jnp.einsum("bij,bnj->bni", c_r, scaled)
  return huber(scaled + c_t[:, None] - p_t, delta, reduction="none").mean(-1)


# --------------------------------------------------------------------------------------------------
# Correlation map


def triplet_loss(corr: jnp.ndarray, pos_hw: jnp.ndarray, alpha: float = 10.0,
                 kind: str = "distance", include_positive: bool = False) -> jnp.ndarray:
  """Soft-margin triplet loss over a correlation map, one value per sample.

  kind='distance' (lower is better, Boosting's d = 2 - 2 NCC, prediction = argmin):
    sum_{(u,v)} log(1 + exp(alpha (d(pos) - d(u, v)))) / (H W - 1).
  kind='similarity' (higher is better, prediction = argmax):
    sum_{(u,v)} log(1 + exp(alpha (s(u, v) - s(pos)))) / (H W - 1).
  The paper's sign is the distance form; on a similarity it would reward the wrong cell.
  `include_positive=False` sums over (u, v) != pos as the paper writes; True adds the positive's
  constant log 2, as Boosting's code does (its normaliser is still H W - 1).

  Args:
    corr: (B, H, W) map.
    pos_hw: (B, 2) integer (row, col) of the ground-truth cell; it must lie inside the map.

  Returns:
    (B,) losses; average over the batch and sum over pyramid levels outside.
  """
  if corr.ndim != 3 or pos_hw.shape != (corr.shape[0], 2):
    raise ValueError(f"triplet_loss needs corr (B, H, W) and pos_hw (B, 2), got {corr.shape} and "
                     f"{pos_hw.shape}")
  if kind not in ("distance", "similarity"):
    raise ValueError(f"triplet_loss: kind must be 'distance' or 'similarity', got {kind!r}")
  b, h, w = corr.shape
  if h * w < 2:
    raise ValueError(f"triplet_loss needs at least two cells, got a {h}x{w} map")
  flat = corr.reshape(b, h * w)  # (B, HW)
  pos = (pos_hw[:, 0] * w + pos_hw[:, 1]).astype(jnp.int32)  # (B,)
  at_pos = jnp.take_along_axis(flat, pos[:, None], axis=1)  # (B, 1)
  margin = at_pos - flat if kind == "distance" else flat - at_pos  # > 0: a negative beats pos
  per = jax.nn.softplus(alpha * margin)  # (B, HW), log(1 + exp(.)) without overflow
  if not include_positive:
    per = jnp.where(jnp.arange(h * w)[None] == pos[:, None], 0, per)
  return per.sum(-1) / (h * w - 1)


# --------------------------------------------------------------------------------------------------
# Pi3's own training loss (for fine-tuning the ground branch and as a parity check)

# Pi3's training datasets whose depth is good enough for its normal loss (its high- and
# middle-quality lists); a sample gets the normal term when its dataset name is here.
PI3_NORMAL_LOSS_DATASETS = (
    "BlinkVision", "Game", "GameNew", "DynamicStereo", "FlyingThings3D", "GTA-sfm", "Hypersim",
    "MatrixCity", "MidAir", "Monkaa", "PointOdyssey", "Sintel", "Spring", "TarTanAir", "Unreal4k",
    "VirtualKitti", "Habitat", "BlendedMVG", "BlendedMVS", "DTU", "ETH3D", "ScanNet", "Scannetpp",
    "Taskonomy")


def _mean_valid_norm(pts: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  """(B, N, H, W, 3), (B, N, H, W) -> (B,) mean point norm over the valid pixels."""
  norms = jnp.where(mask, jnp.linalg.norm(pts, axis=-1), 0)
  return norms.sum((1, 2, 3)) / (mask.sum((1, 2, 3)).astype(pts.dtype) + 1e-8)


def _resample_valid(a: jnp.ndarray, mask: jnp.ndarray, size: int) -> jnp.ndarray:
  """The valid rows of a (P, C), in order, resampled to `size` rows by nearest index i n / size.

  torch's F.interpolate(mode='nearest') on the valid list, with its float32 index arithmetic
  floor(i * (float(n) / size)), which can differ from exact integers by one for large n.
  With no valid row, ones (as Pi3 does), which makes the scale fit return 1.
  """
  n = mask.sum()
  order = jnp.argsort(~mask, stable=True)  # valid indices first, in order
  scale = n.astype(jnp.float32) / jnp.float32(size)
  src = jnp.floor(jnp.arange(size, dtype=jnp.float32) * scale).astype(jnp.int32)
  src = jnp.minimum(src, jnp.maximum(n - 1, 0))  # (size,)
  out = a[order[src]]
  return jnp.where(n > 0, out, jnp.ones_like(out))


def _depth_edge(depth: jnp.ndarray, rtol: float) -> jnp.ndarray:
  """(..., H, W) -> bool: (max - min of the 3x3 neighbourhood) / depth > rtol; 0/0 is no edge."""
  pad = [(0, 0)] * (depth.ndim - 2) + [(1, 1), (1, 1)]
  win = (1,) * (depth.ndim - 2) + (3, 3)
  hi = jax.lax.reduce_window(jnp.pad(depth, pad, constant_values=-jnp.inf), -jnp.inf, jax.lax.max,
                             win, (1,) * depth.ndim, "VALID")
  lo = jax.lax.reduce_window(jnp.pad(depth, pad, constant_values=jnp.inf), jnp.inf, jax.lax.min,
                             win, (1,) * depth.ndim, "VALID")
  ratio = (hi - lo) / depth
  return jnp.nan_to_num(ratio, nan=0.0) > rtol  # +-inf stay infinite, like torch's nan_to_num


def _norm(x: jnp.ndarray) -> jnp.ndarray:
  """|x| over the last axis with gradient 0 at x = 0, as torch's norm (jnp's is NaN there, which a
  mask would turn into NaN * 0 = NaN: invalid pixels have GT points at 0)."""
  sq = jnp.sum(x * x, axis=-1)
  return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _normal_loss(pts: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  """Pi3's per-sample normal loss: (B, N, H, W, 3) x2, (B, N, H, W) -> (B,) sums (not yet averaged).

  Each 2x2 cell gives four triangle normals, one per corner left out; the angle between predicted
  and GT normals is clamped to [1, 90] deg and smoothed (smooth-L1, beta 3 deg).
  """
  mask = mask & ~_depth_edge(gt[..., 2], rtol=0.03)
  lo, hi = math.radians(1), math.radians(90)
  beta = math.radians(3)
  corners = lambda a: (a[:, :, :-1, :-1], a[:, :, :-1, 1:], a[:, :, 1:, :-1], a[:, :, 1:, 1:])
  p, g, m = corners(pts), corners(gt), corners(mask)  # lu, ru, ld, rd
  # (apex, first, second) corner indices: normal = (first - apex) x (second - apex).
  triangles = ((3, 1, 2), (1, 0, 3), (0, 2, 1), (2, 3, 0))
  total = 0
  for apex, a, b in triangles:
    n_p = jnp.cross(p[a] - p[apex], p[b] - p[apex])
    n_g = jnp.cross(g[a] - g[apex], g[b] - g[apex])
    ang = jnp.arctan2(_norm(jnp.cross(n_p, n_g)) + 1e-12, (n_p * n_g).sum(-1))
    ang = jnp.clip(ang, lo, hi)
    err = jnp.where(ang < beta, 0.5 * ang ** 2 / beta, ang - 0.5 * beta)
    total = total + jnp.where(m[a] & m[b] & m[apex], err, 0)
  return total.sum((1, 2, 3))


def pi3_loss(pred_local_points: jnp.ndarray, pred_c2w: jnp.ndarray, gt_world_points: jnp.ndarray,
             gt_valid: jnp.ndarray, gt_c2w: jnp.ndarray, normal_samples: jnp.ndarray,
             align_res: int = 4096, view_mask: Optional[jnp.ndarray] = None,
             conf: Optional[jnp.ndarray] = None, sky: Optional[jnp.ndarray] = None,
             conf_threshold: float = 0.02):
  """Pi3's training loss (local point loss + normal loss + 0.1 camera loss), re-derived in jnp.

  GT is moved into camera 0's frame and divided by the mean norm of its valid points; the
  prediction is divided by the mean norm of its valid *local* points. A per-sample L1 scale S
  (`beta_hat` on `align_res` nearest-resampled valid points, weights 1 / max(z, 0.1 mean z)) aligns
  the prediction; the camera term compares all ordered relative poses inv(P_i) P_j (i != j), with
  predicted translations times S: 100 Huber_0.1(t) + mean clamped geodesic(R). A sample without a
  valid pixel has no scale on either side: its rotations count, its translations do not.

  With `conf` (the confidence logits), Pi3's confidence term joins the total with weight 0.05:
  binary cross-entropy towards "this pixel's weighted point error is below `conf_threshold`" on
  the valid pixels, plus cross-entropy towards 0 on the `sky` pixels (a sky pixel that is also valid
  counts as valid), each a mean over its pixels. Pi3 finds its sky with a segmentation network;
  the caller says where it is.

  Args:
    pred_local_points: (B, N, H, W, 3) predicted points in each camera's frame.
    pred_c2w: (B, N, 4, 4) predicted camera-to-world poses.
    gt_world_points: (B, N, H, W, 3) GT world points.
    gt_valid: (B, N, H, W) bool.
    gt_c2w: (B, N, 4, 4) GT camera-to-world poses.
    normal_samples: (B,) bool, the samples that get the normal loss (see PI3_NORMAL_LOSS_DATASETS).
    view_mask: optional (B, N) bool, False on padded views: their pixels and every camera pair
      that involves them are left out. View 0 must be real (the GT frame is camera 0's). With a
      single real view there is no pair and the camera loss is 0.
    conf: optional (B, N, H, W, 1) predicted confidence logits.
    sky: optional (B, N, H, W) bool, with `conf`: the pixels that see no surface.

  Returns:
    (total, details): details holds 'point_loss', 'camera_loss', 'local_pts_loss',
    'normal_loss', 'trans_loss', 'rot_loss' and 'S_opt_local' (B,); with `conf` also 'conf_loss'
    and 'conf_positive' (the fraction of valid pixels whose target is 1).
  """
  b, n, h, w, _ = pred_local_points.shape
  dt = pred_local_points.dtype
  view_mask = jnp.ones((b, n), bool) if view_mask is None else view_mask
  gt_valid = gt_valid & view_mask[:, :, None, None]
  # GT into camera 0, then unit mean norm.
  w2c0 = geometry.invert_pose(gt_c2w[:, :1])  # (B, 1, 4, 4)
  gt_pts = geometry.transform_points(w2c0, gt_world_points)
  poses = w2c0 @ gt_c2w  # (B, N, 4, 4)
  has = gt_valid.any((1, 2, 3))
  nf = jnp.where(has, _mean_valid_norm(gt_pts, gt_valid), 1)  # (B,)
  gt_pts = gt_pts / nf[:, None, None, None, None]
  poses = poses.at[..., :3, 3].divide(nf[:, None, None])
  gt_local = geometry.transform_points(geometry.invert_pose(poses), gt_pts)  # (B, N, H, W, 3)
  # Prediction to unit mean norm of its valid local points.
  # A sample without a valid pixel (padding, or no depth) keeps its scale: 0 / 0 would send NaN
  # into its camera pairs and, through the masks' zero cotangents, into every gradient.
  nf_pred = jnp.where(has, _mean_valid_norm(pred_local_points, gt_valid), 1)
  pred_pts = pred_local_points / nf_pred[:, None, None, None, None]
  pred_poses = pred_c2w.at[..., :3, 3].divide(nf_pred[:, None, None])

  z = gt_local[..., 2]  # (B, N, H, W)
  vm = gt_valid.astype(dt)
  mean_z = (z * vm).mean((-2, -1), keepdims=True) / (vm.mean((-2, -1), keepdims=True) + 1e-7)
  weight = 1 / (jnp.maximum(z, 0.1 * mean_z) + 1e-6)

  def scale_of(pp, gg, ww, mm):
    mm = mm.reshape(-1)
    pick = lambda a: _resample_valid(a.reshape(mm.shape[0], -1), mm, align_res)
    return beta_hat(pick(pp), pick(gg), pick(ww)[:, 0])

  s = jax.lax.stop_gradient(jax.vmap(scale_of)(pred_pts, gt_local, weight, gt_valid))
  s = jnp.where(s <= 0, -s, s)  # (B,)
  aligned = s[:, None, None, None, None] * pred_pts

  err = jnp.abs(aligned - gt_local) * weight[..., None]  # (B, N, H, W, 3)
  count = jnp.maximum(gt_valid.sum(), 1).astype(dt)
  local_pts_loss = jnp.where(gt_valid[..., None], err, 0).sum() / (3 * count)
  per_sample = _normal_loss(aligned, gt_local, gt_valid)  # (B,)
  # Normalised by the 2x2 cells of the real views of the samples that get the term.
  cells = jnp.where(normal_samples, view_mask.sum(1), 0).sum() * (h - 1) * (w - 1)
  normal_loss = jnp.where(
      cells > 0,
      jnp.where(normal_samples, per_sample, 0).sum() / jnp.maximum(cells, 1) / (4 * max(h, w)), 0)

  pred_poses = pred_poses.at[..., :3, 3].multiply(s[:, None, None])
  rel = lambda p: geometry.invert_pose(p)[:, :, None] @ p[:, None]  # (B, N, N, 4, 4), [i, j] = inv(P_i) P_j
  rp, rg = rel(pred_poses), rel(poses)
  pairs = ~jnp.eye(n, dtype=bool) & view_mask[:, :, None] & view_mask[:, None, :]  # (B, N, N)
  n_pairs = jnp.maximum(pairs.sum(), 1).astype(dt)  # no pair (one view): both terms are 0
  # Translations only where a valid pixel gave both sides a scale (else Pi3 units vs metres).
  t_pairs = pairs & has[:, None, None]
  t_err = huber(rp[..., :3, 3] - rg[..., :3, 3], 0.1, reduction="none")  # (B, N, N, 3)
  trans_loss = (jnp.where(t_pairs[..., None], t_err, 0).sum()
                / (3 * jnp.maximum(t_pairs.sum(), 1).astype(dt)))
  r_err = geodesic_angle_clamped(rp[..., :3, :3], rg[..., :3, :3])  # (B, N, N)
  rot_loss = jnp.where(pairs, r_err, 0).sum() / n_pairs
  point_loss = local_pts_loss + normal_loss
  camera_loss = 100 * trans_loss + rot_loss
  details = dict(point_loss=point_loss, camera_loss=camera_loss, local_pts_loss=local_pts_loss,
                 normal_loss=normal_loss, trans_loss=trans_loss, rot_loss=rot_loss, S_opt_local=s)
  total = point_loss + 0.1 * camera_loss
  if conf is None:
    return total, details
  good = jax.lax.stop_gradient(err.mean(-1)) < conf_threshold  # (B, N, H, W)
  logits = conf[..., 0].astype(dt)
  bce = lambda target: optax.sigmoid_binary_cross_entropy(logits, target.astype(dt))
  mean_over = lambda x, m: jnp.where(m, x, 0).sum() / jnp.maximum(m.sum(), 1).astype(dt)
  sky = jnp.zeros_like(gt_valid) if sky is None else sky & view_mask[:, :, None, None] & ~gt_valid
  details["conf_loss"] = mean_over(bce(good), gt_valid) + mean_over(bce(jnp.zeros_like(good)), sky)
  details["conf_positive"] = jnp.where(gt_valid, good, False).sum() / count
  return total + 0.05 * details["conf_loss"], details
