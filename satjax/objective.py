"""The training objective: targets from a batch, predictions with the BEV correlation, the loss terms.

    targets(batch)                              ground truth, on device (docs/conventions.md)
    predict(model_config, config, params, batch)
                                                the model's forward, then ground features splatted
                                                into a bird's-eye view and correlated with the
                                                satellite features
    loss(model_config, config, predictions, targets)
                                                (total, terms); every term a (sum, count) pair

Every term is a (sum, count) pair over the samples, views or pixels where it is defined, so a term
with nothing valid adds nothing, and sums and counts add up exactly over batches, devices and hosts:
  scale    samples with valid depth          (beta - beta_hat)^2 / (beta_hat^2 + sigma)
  rot      real views                        angle((C_r T_r,i)^T P_r,i)
  trans    real views (views > 0 only where beta_hat is known; view 0's is beta_hat-free)
                                             Huber(beta_hat [C_r] T_t,i + C_t - P_t,i), mean over xyz
  triplet  samples whose true position lies in the correlation map
                                             soft-margin triplet over d = 2 - 2 NCC, alpha = 10
  points   valid depth pixels                |beta_hat (X + dX) - X_gt| / z_gt, mean over xyz
and, when the model has a ground-only baseline (SatMetricConfig.ground_only_baseline), its
baseline_scale, baseline_rot and baseline_trans with the same weights. `total` is
sum_k weight_k * sum_k / max(count_k, 1).

The points term is ours: the paper trains the correction dX in stage 2 but prints no loss for it
beyond the triplet's. It compares the corrected points at the ground-truth scale, like the
translation term, so the correction learns shape and not scale; weighted by 1/z_gt, as Pi3's local
point loss is, so near and far points count alike (Pi3 floors z at a tenth of the scene's mean
depth; this term does not).

The BEV (docs/conventions.md): ground features f_ground are splatted at points_sat, each weighted by
the sigmoid of Pi3's confidence, with the predicted camera 0 moved to the origin, on the
satellite's own grid (satellite_size cells of meters_per_pixel); the correlation map then scores
every translation of camera 0, so the positive is the true camera position `gps_true[:2]`, and
`decode` of the map is a position estimate.
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from satjax import bev, geometry, losses, static_config
from satjax.models import satmetric


@dataclasses.dataclass(frozen=True)
class LossWeights:
  scale: float = 1.0
  rot: float = 1.0
  trans: float = 1.0
  triplet: float = 1.0
  points: float = 1.0


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
  meters_per_pixel: float = 0.8      # of the satellite patches (the pipeline's); the BEV grid's cell
  search_radius_m: float = 20.0 * math.sqrt(2.0)  # covers the +-20 m noise square in any rotation
  bev_z_min: float = -0.5            # height band of the splatted points above the ground, metres
  bev_z_max: float = 3.0
  scale_sigma: float = 1e-6
  huber_delta: float = 1.0           # metres
  triplet_alpha: float = 10.0
  triplet_include_positive: bool = False  # False: the paper's sum over (u, v) != positive
  # Localisation (predict(localize=True), not the loss): the correlation searched over
  # yaw_search_steps headings evenly within +-yaw_search_deg of the predicted one (1: C_r's only).
  # The default covers the +-10 degree noise protocol at 1 degree steps.
  yaw_search_deg: float = 10.0
  yaw_search_steps: int = 21
  # Then, at the found heading, the BEV scaled about camera 0 by scale_search_steps factors evenly
  # within 1 +- scale_search (1: beta's only): a scale a few percent off stretches the far facades
  # by metres along the road.
  scale_search: float = 0.15
  scale_search_steps: int = 7
  # Each splatted point weighs sigmoid(Pi3's confidence logit): the sky and what Pi3 doubts fade
  # from the BEV (False: every point of a real view weighs 1).
  bev_confidence: bool = True
  weights: LossWeights = dataclasses.field(default_factory=LossWeights)


def default_config() -> ml_collections.ConfigDict:
  """The `objective` block of a training config (`meters_per_pixel` must equal the data's)."""
  return static_config.to_config(ObjectiveConfig())


TERMS = ("scale", "rot", "trans", "triplet", "points")
BASELINE_TERMS = ("baseline_scale", "baseline_rot", "baseline_trans")


# --------------------------------------------------------------------------------------------------
# Targets


def pixel_rays(intrinsics: jax.Array, H: int, W: int) -> jax.Array:
  """K^-1 (j + 1/2, i + 1/2, 1): (..., 3, 3) -> (..., H, W, 3) rays of the pixel centres (z = 1)."""
  u, v = jnp.meshgrid(jnp.arange(W, dtype=jnp.float32) + 0.5, jnp.arange(H, dtype=jnp.float32) + 0.5)
  pix = jnp.stack([u, v, jnp.ones_like(u)], axis=-1)  # (H, W, 3)
  return jnp.einsum("...ij,hwj->...hwi", jnp.linalg.inv(intrinsics.astype(jnp.float32)), pix)


def targets(batch: dict[str, jax.Array]) -> dict[str, jax.Array]:
  """Ground truth of a batch (the pipeline's keys), everything on device.

  Returns gt_local_points (B, N, H, W, 3) metres in each camera's frame, point_mask (B, N, H, W)
  (valid depth on real views of real samples), view_mask (B, N) (real views of real samples),
  gt_poses (B, N, 4, 4) camera -> satellite frame, gt_relative_poses (B, N, 4, 4) camera i ->
  camera 0, gps_true (B, 3), has_depth (B,).
  """
  depth = batch["depth"].astype(jnp.float32)
  B, N, H, W = depth.shape
  view_mask = batch.get("view_mask", jnp.ones((B, N), bool))
  if "sample_mask" in batch:
    view_mask = view_mask & batch["sample_mask"][:, None]
  points = pixel_rays(batch["intrinsics"], H, W) * depth[..., None]  # (B, N, H, W, 3)
  point_mask = (depth > 0) & jnp.isfinite(depth) & view_mask[:, :, None, None]
  poses = batch["cam_to_world"].astype(jnp.float32)
  return {
      "gt_local_points": jnp.where(point_mask[..., None], points, 0.0),
      "point_mask": point_mask,
      "view_mask": view_mask,
      "gt_poses": poses,
      "gt_relative_poses": geometry.relative_to_first(poses),
      "gps_true": batch["gps_true"].astype(jnp.float32),
      "has_depth": point_mask.any((1, 2, 3)),
  }


# --------------------------------------------------------------------------------------------------
# Predictions


def bev_search(config: ObjectiveConfig, satellite_size: int) -> tuple[bev.BevGrid, bev.Search]:
  """The BEV grid (the satellite's own: satellite_size cells of meters_per_pixel) and the search."""
  grid = bev.BevGrid(satellite_size, config.meters_per_pixel, config.bev_z_min, config.bev_z_max)
  return grid, bev.make_search(grid, satellite_size, config.search_radius_m)


def yaw_offsets(config: ObjectiveConfig) -> jax.Array:
  """(K,) radians: the turns predict(localize=True) tries around C_r's heading (0 for odd K)."""
  if config.yaw_search_steps < 1 or config.yaw_search_deg < 0:
    raise ValueError(f"objective: yaw_search_steps must be >= 1 and yaw_search_deg >= 0, got "
                     f"{config.yaw_search_steps} and {config.yaw_search_deg}")
  half = math.radians(config.yaw_search_deg) if config.yaw_search_steps > 1 else 0.0
  return jnp.linspace(-half, half, config.yaw_search_steps)


def scale_factors(config: ObjectiveConfig) -> jax.Array:
  """(L,) the factors predict(localize=True) tries on beta (1 among them for odd L)."""
  if config.scale_search_steps < 1 or not 0 <= config.scale_search < 1:
    raise ValueError("objective.scale_search_steps must be >= 1 and scale_search in [0, 1), got "
                     f"{config.scale_search_steps} and {config.scale_search}")
  half = config.scale_search if config.scale_search_steps > 1 else 0.0
  return jnp.linspace(1 - half, 1 + half, config.scale_search_steps)


def predict(model_config: satmetric.SatMetricConfig, config: ObjectiveConfig, params: Any,
            batch: dict[str, jax.Array], localize: bool = False) -> dict[str, Any]:
  """The model's outputs (satmetric.forward) plus, with the satellite branch:

    bev (B, S, S, a), bev_occupancy (B, S, S)   ground features splatted around the camera 0
    corr (B, M, M)                              d = 2 - 2 NCC over translations of camera 0
    position_corr (B, 2)                        decode(corr): camera 0's (x, y), metres, no gradient

  With `localize` (evaluation, inference) the BEV is splatted at every heading of `yaw_offsets`
  around camera 0 instead (`bev.search_yaw`, no bev output) and each sample keeps the heading whose
  map reaches the lowest distance; at that heading, the BEV scaled about camera 0 by each of
  `scale_factors` (`bev.search_scale`) likewise. corr and position_corr are the best map's, yaw_corr
  (B,) is camera 0's yaw, radians, and scale_corr (B,) beta times the found factor. A heading off
  by a few degrees, or a scale off by a few percent, moves far facades by metres in the BEV, and
  the regressed C_r alone barely improves on the prior's.
  """
  out = satmetric.forward(model_config, params, batch["images"], batch["satellite"],
                          batch["gps_noisy"], batch.get("view_mask"))
  if not model_config.use_satellite:
    return out
  B, N = batch["images"].shape[:2]
  grid, search = bev_search(config, batch["satellite"].shape[1])
  view_mask = batch.get("view_mask", jnp.ones((B, N), bool))
  # points_sat composed again with a padded view's pose and points replaced (I, 0): its weight 0
  # keeps it out of the BEV, and this its non-finite values out of the gradients of beta, C and
  # dX (0 * NaN is NaN), as in the loss; the real views' points are out["points_sat"].
  real = view_mask[:, :, None, None, None]
  points_sat = satmetric.compose_metric(
      jnp.where(real, out["local_points"], 0.0),
      jnp.where(view_mask[..., None, None], out["relative_poses"], jnp.eye(4)),
      jnp.where(real, out["delta_points"], 0.0), out["beta"], out["C_r"], out["C_t"],
      model_config.pose_composition)["points_sat"]
  centred = points_sat - jnp.concatenate(
      [out["C_t"][:, :2], jnp.zeros((B, 1))], axis=-1)[:, None, None, None]  # camera 0 at (0, 0)
  weights = jnp.broadcast_to(view_mask[:, :, None, None], centred.shape[:-1]).astype(jnp.float32)
  if config.bev_confidence:
    weights = weights * jax.nn.sigmoid(jnp.where(real[..., 0], out["conf"][..., 0], 0.0))
  if not localize:
    feats, occupancy = bev.splat(out["f_ground"], centred, weights, grid)
    corr = bev.correlate(feats, out["f_sat"], jnp.minimum(occupancy, 1.0), search)
    return {**out, "bev": feats, "bev_occupancy": occupancy, "corr": corr,
            "position_corr": jax.lax.stop_gradient(bev.decode(corr, search))}
  features, sat = out["f_ground"], out["f_sat"]
  corr, position, turn = bev.search_yaw(features, centred, weights, sat, grid, search,
                                        yaw_offsets(config))
  factor = jnp.ones_like(turn)
  if config.scale_search_steps > 1:
    camera = jnp.concatenate([jnp.zeros((B, 2)), out["C_t"][:, 2:]], -1)  # camera 0, centred
    corr, position, factor = bev.search_scale(features, bev.turn(centred, turn), weights, sat,
                                              grid, search, scale_factors(config), camera)
  return {**out, "corr": corr, "position_corr": position,
          "yaw_corr": geometry.heading(geometry.yaw_rotation(turn) @ out["C_r"]),
          "scale_corr": out["beta"] * factor}


def triplet_positive(config: ObjectiveConfig, satellite_size: int, gps_true: jax.Array
                     ) -> tuple[jax.Array, jax.Array]:
  """(B, 2) int32 (row, col) of the true camera-0 position in the correlation map, (B,) inside it."""
  _, search = bev_search(config, satellite_size)
  cell = jnp.round(search.translation_to_cell(gps_true[:, :2])).astype(jnp.int32)
  inside = jnp.all((cell >= 0) & (cell < search.map_size), axis=-1)
  return jnp.clip(cell, 0, search.map_size - 1), inside


# --------------------------------------------------------------------------------------------------
# Loss


def _pose_terms(C_r: jax.Array, C_t: jax.Array, pred: dict, tgt: dict, beta_hat: jax.Array,
                config: ObjectiveConfig, rotate: bool) -> dict:
  """rot and trans (sum, count) pairs of one set of (beta, C) predictions."""
  view_mask = tgt["view_mask"]
  # A padded view's pose is the identity before any term reads it: masked_sum keeps its values
  # out of the loss, and this its non-finite ones out of the gradients (0 * NaN is NaN).
  T = jnp.where(view_mask[..., None, None], pred["relative_poses"], jnp.eye(4))
  rot = losses.rotation_loss(C_r, T[..., :3, :3], tgt["gt_poses"][..., :3, :3])  # (B, N)
  trans = losses.translation_loss(T[..., :3, 3], C_t, beta_hat, tgt["gt_poses"][..., :3, 3],
                                  config.huber_delta, C_r if rotate else None)  # (B, N)
  # Views after the first need beta_hat to place them; the first is at T = I and needs none.
  trans_mask = view_mask & (tgt["has_depth"][:, None] | (jnp.arange(T.shape[1]) == 0))
  return {"rot": masked_sum(rot, view_mask), "trans": masked_sum(trans, trans_mask)}


def masked_sum(values: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(sum of values where mask, count of mask), both float32 scalars; masked NaNs stay out of the
  value (their gradients are the caller's: mask the inputs too)."""
  mask = jnp.broadcast_to(mask, values.shape)
  return (jnp.sum(jnp.where(mask, values, 0.0)).astype(jnp.float32),
          jnp.sum(mask).astype(jnp.float32))


def loss(model_config: satmetric.SatMetricConfig, config: ObjectiveConfig, pred: dict[str, Any],
         tgt: dict[str, jax.Array]) -> tuple[jax.Array, dict[str, tuple[jax.Array, jax.Array]]]:
  """The weighted total and every term as a (sum, count) pair (see the module docstring).

  pred: `predict`'s outputs; tgt: `targets(batch)`. Also returns, for logging, beta_hat as a
  (sum, count) over samples with depth.
  """
  X = pred["local_points"]
  # beta_hat is a target: the L1-optimal scale of the frozen Pi3 points, no gradient through it.
  bh = jax.lax.stop_gradient(jax.vmap(losses.beta_hat)(
      X, tgt["gt_local_points"], None, tgt["point_mask"]))  # (B,), 0 without depth
  has_depth = tgt["has_depth"]
  rotate = model_config.pose_composition == "similarity"

  terms = {"scale": masked_sum(losses.scale_loss(pred["beta"], bh, config.scale_sigma), has_depth)}
  terms.update(_pose_terms(pred["C_r"], pred["C_t"], pred, tgt, bh, config, rotate))
  if "corr" in pred:
    pos, inside = triplet_positive(config, pred["f_sat"].shape[1], tgt["gps_true"])
    trip = losses.triplet_loss(pred["corr"], pos, config.triplet_alpha, "distance",
                               config.triplet_include_positive)  # (B,)
    terms["triplet"] = masked_sum(trip, inside & tgt["view_mask"][:, 0])
  z = tgt["gt_local_points"][..., 2:]
  corrected = jnp.where(tgt["point_mask"][..., None], X + pred["delta_points"], 0.0)  # as T above
  err = jnp.abs(bh[:, None, None, None, None] * corrected - tgt["gt_local_points"])
  per_pixel = jnp.mean(err / jnp.where(tgt["point_mask"][..., None], z, 1.0), axis=-1)
  terms["points"] = masked_sum(per_pixel, tgt["point_mask"])
  if "baseline" in pred:
    base = pred["baseline"]
    terms["baseline_scale"] = masked_sum(
        losses.scale_loss(base["beta"], bh, config.scale_sigma), has_depth)
    for k, v in _pose_terms(base["C_r"], base["C_t"], pred, tgt, bh, config, rotate).items():
      terms[f"baseline_{k}"] = v

  weights = dataclasses.asdict(config.weights)
  weight = lambda name: weights[name.removeprefix("baseline_")]
  total = sum(weight(k) * s / jnp.maximum(c, 1.0) for k, (s, c) in terms.items())
  terms["beta_hat"] = masked_sum(bh, has_depth)
  return total, terms


def mean_terms(terms: dict[str, tuple[Any, Any]]) -> dict[str, float]:
  """{name: sum / count} of (sum, count) pairs on the host (nan where a term counted nothing)."""
  return {k: float(s) / float(c) if float(c) > 0 else math.nan for k, (s, c) in terms.items()}
