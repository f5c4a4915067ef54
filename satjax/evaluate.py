"""Evaluation: the paper's protocols on a trained model, what `python eval.py` runs.

    eval sources -> pipeline (every sample once, padded last batch) -> one jitted predict
    -> each protocol's per-batch stats (satjax.metrics: exact (sum, count) pairs, per-sample
       medians) -> gathered over hosts -> DIR/eval/<protocol>.json, a Markdown table, pictures

Protocols (an explicit table, `PROTOCOLS`):
  mono_depth    paper Table 1: the model on view 0 alone (the others masked out), metric depth
  video_depth   Table 2: every view; rows "GT scale" (one scale per sequence, Pi3's L1 fit of
                the depth) and "Ours" (metric as predicted: the paper's "Pred")
  pointcloud    Table 3: Accuracy / Completion / Normal Consistency of the satellite-frame point
                cloud; "GT scale" rows align by Sim(3), "Ours" rigidly (scale errors show)
  localization  Tables 4-5: position, lateral, longitudinal, yaw errors and recalls from the prior,
                the prior's own errors beside them, and recall against a correlation confidence
  ablation      Table 6: Acc / Comp / NC of "w/o Sat" (the in-run ground-only baseline, when the
                model has one), "w/o Correction" (dX = 0) and the full model
The depth and point-cloud tables have the frozen base Pi3 aligned to the ground-truth scale
("Pi3, GT scale"); the depth, point-cloud and localisation tables have other methods'
predictions, "<method> (Pred)" (and in the depth and point-cloud tables "<method> (GT scale)", at
its own optimal scale), when the config names files of them (docs/evaluation.md has the format).

Rows of the depth tables: "Ours" (beta (X + dX)), "Ours, the correlation's β" (scale_corr (X + dX):
beta refined by the localisation's scale search), "w/o Sat" (the baseline's beta X), and at their
own optimal scales, fitted to the depth as Pi3's depth protocols fit it, "Ours, GT scale" (X + dX)
and "Pi3, GT scale" (X). The scale error of a sample is |beta / beta_hat - 1|, beta_hat the
L1-optimal scale of the points X (the scale loss's target).
"""

import functools
import json
import math
import os
import zipfile
import zlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from satjax import bev, geometry, hosts, losses, metrics, objective, sharding, viz, writer
from satjax.data import geo, pipeline
from satjax.models import precision, satmetric

MIN_CONFIDENCE = 0.1  # on sigmoid(conf): Pi3's own threshold for its point clouds


def trusted(conf: np.ndarray, min_confidence: float = MIN_CONFIDENCE) -> np.ndarray:
  """The pixels whose Pi3 confidence logits `conf` reach sigmoid(conf) >= min_confidence."""
  return 1 / (1 + np.exp(-np.asarray(conf, np.float64))) >= min_confidence

# --------------------------------------------------------------------------------------------------
# What every protocol reads: one jitted predict per run


def eval_data_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The data block for evaluation: every sample once, in order, all its views, no augmentation;
  a record that cannot be read stops it naming the file (training may skip such records)."""
  d = ml_collections.ConfigDict(config.data.to_dict())
  d.update(batch_size=int(config.eval.batch_size), shuffle=False, num_epochs=1,
           drop_remainder=False, random_views=False, random_crop=False, min_views=1,
           skip_bad_samples=False)
  return d


def gt_scale(X: jax.Array, gt_points: jax.Array, point_mask: jax.Array,
             max_depth: float | None) -> jax.Array:
  """(B,) beta-hat of the scale error: the L1-optimal scale of X (B, N, H, W, 3) onto the ground
  truth over the pixels the depth columns score (0 < gt < max_depth), not over depths the table
  leaves out."""
  if max_depth:
    point_mask = point_mask & (gt_points[..., 2] < max_depth)
  return jax.vmap(losses.beta_hat)(X, gt_points, None, point_mask)


@functools.lru_cache(maxsize=8)
def make_predict(model: satmetric.SatMetricConfig, obj: objective.ObjectiveConfig,
                 sharding: jax.sharding.Sharding | None = None,
                 max_depth: float | None = None) -> Callable:
  """(params, batch) -> everything the protocols read, every output split over the batch like
  `sharding`. Built once per (model, objective, sharding, max_depth: config.eval's): the
  evaluations of a run share one executable per batch shape."""

  def predict(params, batch):
    pred = objective.predict(model, obj, params, batch, localize=True)
    tgt = objective.targets(batch)
    X = pred["local_points"]
    fit = lambda p: gt_scale(p, tgt["gt_local_points"], tgt["point_mask"], max_depth)
    out = {k: pred[k] for k in ("beta", "C_r", "C_t", "local_points", "delta_points",
                                "metric_camera_poses", "relative_poses", "points_sat")}
    out["conf"] = pred["conf"][..., 0]  # (B, N, H, W) logits
    out.update(beta_hat=fit(X), gt_local_points=tgt["gt_local_points"],
               point_mask=tgt["point_mask"], view_mask=tgt["view_mask"],
               pose=jnp.concatenate([pred["C_t"][:, :2], geometry.heading(pred["C_r"])[:, None]],
                                    -1))
    if "corr" in pred:
      out.update({k: pred[k] for k in ("corr", "position_corr", "yaw_corr", "scale_corr")})
    if "baseline" in pred:  # the ground-only beta and C, placing the uncorrected points
      b = pred["baseline"]
      placed = satmetric.compose_metric(X, pred["relative_poses"], jnp.zeros_like(X), b["beta"],
                                        b["C_r"], b["C_t"], model.pose_composition)
      out["baseline"] = {"beta": b["beta"], "points_sat": placed["points_sat"],
                         "pose": jnp.concatenate([b["C_t"][:, :2],
                                                  geometry.heading(b["C_r"])[:, None]], -1)}
    return out

  return jax.jit(predict, out_shardings=sharding)


def held_for_inference(model: satmetric.SatMetricConfig, predict: Callable, params: Any,
                       batch: dict[str, Any]) -> Any:
  """With a 16-bit compute dtype, params with the weights the model casts to it held cast
  (`precision.cast_as_read` on `predict`): the same predictions to the bit, without casting them
  again for every batch (on a CPU, half the time of a bf16 Pi3-large forward). float32: params."""
  if jnp.dtype(model.pi3.compute_dtype).itemsize >= 4:
    return params
  return precision.cast_as_read(predict, params, batch)


def only_view_0(batch: dict[str, Any]) -> dict[str, Any]:
  """The batch with every view but the query masked out: the model sees a single image."""
  mask = np.asarray(batch["view_mask"]).copy()
  mask[:, 1:] = False
  return {**batch, "view_mask": mask}


# --------------------------------------------------------------------------------------------------
# Protocols: update(batch, pred) per batch (host numpy), then stats; rows -> {metric: value}


def _depth_rows(pred: dict) -> dict[str, np.ndarray]:
  """{row: (B, N, H, W) depth}: the model's metric predictions, and the scale-free depth of the
  GT-scale rows (`_depth_alignment` scales each)."""
  X, dX = pred["local_points"], pred["delta_points"]
  beta = pred["beta"][:, None, None, None]
  rows = {"Ours": beta * (X + dX)[..., 2]}
  if "scale_corr" in pred:  # the localisation's scale search refines beta
    rows["Ours, the correlation's β"] = pred["scale_corr"][:, None, None, None] * (X + dX)[..., 2]
  rows.update({"Ours, GT scale": (X + dX)[..., 2], "Pi3, GT scale": X[..., 2]})
  if "baseline" in pred:
    rows["w/o Sat"] = pred["baseline"]["beta"][:, None, None, None] * X[..., 2]
  return rows


def _depth_alignment(row: str) -> str:
  """A depth row's alignment in `metrics.depth_metrics`: a "GT scale" row is scored at its optimal
  scale as Pi3's depth protocols fit it (10 IRLS steps towards the L1 scale of the depth, per frame
  for mono, per sequence for video: Pi3's monodepth `median-scale` and videodepth `align=scale`);
  the others as they come (metric)."""
  return "irls_scale" if "GT scale" in row else "metric"


class _Protocol:
  """Accumulates per-batch stats of named rows; `result()` gives {row: {metric: value}}."""
  name: str
  view0_only = False

  def __init__(self, config: ml_collections.ConfigDict, extra_rows: dict[str, Any]):
    self.config, self.extra, self.stats = config, extra_rows, {}

  def add(self, row: str, stats: dict) -> None:
    self.stats[row] = metrics.merge(self.stats.get(row, {}), _gather(stats))

  def result(self) -> dict[str, dict[str, float]]:
    return {row: metrics.summarize(s) for row, s in self.stats.items()}

  @classmethod
  def pooled(cls, runs: list["_Protocol"]) -> "_Protocol":
    """The protocol over the samples of several runs (sources) as if they were one: the rows
    every run has, their means over all samples and medians of all values."""
    out = cls(runs[0].config, {})
    runs = [run for run in runs if run.stats]  # a source without records adds nothing
    rows = [r for r in runs[0].stats if all(r in run.stats for run in runs)] if runs else []
    out.stats = {r: metrics.merge(*(run.stats[r] for run in runs)) for r in rows}
    return out


class MonoDepth(_Protocol):
  name = "mono_depth"
  view0_only = True
  columns = ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta_1.25", "delta_1.25^2", "delta_1.25^3")

  def update(self, batch, pred):
    sample = np.asarray(batch["sample_mask"])
    gt = np.asarray(batch["depth"])[:, :1]  # (B, 1, H, W)
    for row, depth in self.rows(batch, pred).items():
      m = metrics.depth_metrics(depth[:, :1], gt, _depth_alignment(row), max_depth=self.max_depth)
      self.add(row, metrics.depth_stats(m, sample[:, None]))
    self.add_scale_error(sample, pred)

  @property
  def max_depth(self) -> float | None:
    return self.config.eval.max_depth or None

  def rows(self, batch, pred) -> dict[str, np.ndarray]:
    files = _file_rows(self.extra, batch, "depth")
    at_gt_scale = {name.replace("(Pred)", "(GT scale)"): d for name, d in files.items()}
    return {**_depth_rows(pred), **files, **at_gt_scale}

  def add_scale_error(self, sample: np.ndarray, pred: dict) -> None:
    """|beta / beta_hat - 1| of the model and the baseline, a median over samples with GT depth."""
    valid = sample & (pred["beta_hat"] > 0)
    beta_hat = np.where(valid, pred["beta_hat"], 1)
    betas = {"Ours": pred["beta"], **(
        {"Ours, the correlation's β": pred["scale_corr"]} if "scale_corr" in pred else {}), **(
        {"w/o Sat": pred["baseline"]["beta"]} if "baseline" in pred else {})}
    self.add("scale error", {k: metrics.Median(np.abs(b / beta_hat - 1), valid)
                             for k, b in betas.items()})


class VideoDepth(MonoDepth):
  name = "video_depth"
  view0_only = False

  def update(self, batch, pred):
    sample = np.asarray(batch["sample_mask"])
    view_mask = np.asarray(pred["view_mask"])  # real views of real samples
    gt = np.where(view_mask[..., None, None], np.asarray(batch["depth"]), 0)  # (B, N, H, W)
    for row, depth in self.rows(batch, pred).items():  # one unit per sequence
      m = metrics.depth_metrics(depth, gt, _depth_alignment(row), max_depth=self.max_depth,
                                pooled_ndim=3)
      self.add(row, metrics.depth_stats(m, sample))
    self.add_scale_error(sample, pred)


def _world_points(pred: dict, which: str) -> np.ndarray:
  """(B, N, H, W, 3) satellite-frame points of a row: 'ours' T' X', 'nocorr' with dX = 0,
  'base' the base Pi3's X (its scale-free frame of view 0; only Sim(3) rows use it)."""
  X, T = pred["local_points"], pred["metric_camera_poses"]
  if which == "ours":
    return pred["points_sat"]
  if which == "nocorr":
    metric = pred["beta"][:, None, None, None, None] * X
    return np.einsum("bnij,bnhwj->bnhwi", T[..., :3, :3], metric) + T[:, :, None, None, :3, 3]
  rel = pred["relative_poses"]
  return np.einsum("bnij,bnhwj->bnhwi", rel[..., :3, :3], X) + rel[:, :, None, None, :3, 3]


# The point-cloud protocols of a batch (pointcloud, ablation) measure the same scenes: while
# `update_runs` updates them, the batch's pred holds under this key a memo per scene
# (`metrics.scene_reconstruction_metrics`) that they share: the ground truth's k-d tree and
# normals, and the rows both have ("Ours"), measured once.
SCENE_MEMOS = "_scene_memos"
RECONSTRUCTION_KEYS = metrics.RECONSTRUCTION_KEYS
MIN_SCENE_POINTS = 32  # fewer valid GT points give no meaningful normals (k = 30 neighbours)


class PointCloud(_Protocol):
  name = "pointcloud"
  columns = ("acc_mean", "acc_median", "comp_mean", "comp_median", "nc_mean", "nc_median")
  rows_of = {"Ours": ("ours", False), "Ours, GT scale": ("ours", True),
             "Pi3, GT scale": ("base", True)}

  def _gt(self, batch, pred):
    poses = np.asarray(batch["cam_to_world"], np.float64)
    gt = pred["gt_local_points"]
    return np.einsum("bnij,bnhwj->bnhwi", poses[..., :3, :3], gt) + poses[:, :, None, None, :3, 3]

  def _points_of(self, mask, index):
    """The valid points of a scene that count: all, or a subset seeded by the record index."""
    keep = np.flatnonzero(mask.reshape(-1))
    limit = self.config.eval.pointcloud_max_points
    if limit and keep.size > limit:  # the same points for every row of a sample
      keep = np.sort(np.random.default_rng(index).choice(keep, limit, replace=False))
    sel = np.zeros(mask.size, bool)
    sel[keep] = True
    return sel.reshape(mask.shape)

  def model_rows(self, pred):
    """{row: ((B, N, H, W, 3) points, whether a Sim(3) aligns them, else a rigid motion)}."""
    return {row: (_world_points(pred, which), scale)
            for row, (which, scale) in self.rows_of.items()}

  def rows(self, batch, pred):
    """The model's rows, and each file's points as Ours and as a GT-scale row."""
    rows = self.model_rows(pred)
    for name, points in _file_rows(self.extra, batch, "points").items():
      rows.update({name: (points, False), name.replace("(Pred)", "(GT scale)"): (points, True)})
    return rows

  def update(self, batch, pred):
    gt, masks = self._gt(batch, pred), np.asarray(pred["point_mask"])
    sample, index = np.asarray(batch["sample_mask"]), np.asarray(batch["index"])
    # Scenes with enough valid GT points count; every row is added on every host and batch (a
    # row with no scene yet is a zero count), so the hosts' gathers stay in step.
    ok = sample & (masks.reshape(len(sample), -1).sum(-1) >= MIN_SCENE_POINTS)
    rows = self.rows(batch, pred)
    scenes = [({r: (points[b], scale) for r, (points, scale) in rows.items()}, gt[b],
               self._points_of(masks[b], int(index[b]))) for b in np.flatnonzero(ok)]
    memos = pred.get(SCENE_MEMOS)
    memos = None if memos is None else [memos.setdefault(int(b), {}) for b in np.flatnonzero(ok)]
    done = iter(metrics.batch_reconstruction_metrics(scenes, self.config.eval.icp_threshold,
                                                     memos=memos))
    per = [next(done) if ok[b] else {} for b in range(len(sample))]
    for row in rows:
      values = {k: np.array([p[row][k] if p else 0.0 for p in per]) for k in RECONSTRUCTION_KEYS}
      self.add(row, metrics.sample_stats(values, ok))


class Ablation(PointCloud):
  name = "ablation"
  rows_of = {"w/o Correction": ("nocorr", False), "Ours": ("ours", False)}

  def rows(self, batch, pred):
    rows = self.model_rows(pred)  # the model's alone: Table 6 has no other methods
    if "baseline" in pred:
      rows = {"w/o Sat": (pred["baseline"]["points_sat"], False), **rows}
    return rows


class Localization(_Protocol):
  name = "localization"
  columns = ("position_mean", "position_median", "lateral_mean", "lateral_median",
             "longitudinal_mean", "longitudinal_median", "yaw_mean", "yaw_median",
             "position_within_1m", "position_within_3m", "position_within_5m",
             "yaw_within_1deg", "yaw_within_3deg", "yaw_within_5deg")
  confidence_fractions = (0.25, 0.5, 0.75, 1.0)

  def __init__(self, config, extra_rows):
    super().__init__(config, extra_rows)
    self.confidence, self.errors = [], []

  def update(self, batch, pred):
    sample, true = np.asarray(batch["sample_mask"]), np.asarray(batch["gps_true"])
    prior = np.asarray(batch["gps_noisy"])
    rows = {"Ours (regression C)": pred["pose"]}
    if "position_corr" in pred:
      ours = np.concatenate([pred["position_corr"], pred["yaw_corr"][:, None]], -1)
      rows = {"Ours": ours, **rows}
    if "baseline" in pred:
      rows["w/o Sat (regression C)"] = pred["baseline"]["pose"]
    rows.update(_file_rows(self.extra, batch, "pose"))
    for i, (row, pose) in enumerate(rows.items()):
      stats = metrics.localisation_stats(pose, true, prior if i == 0 else None, sample)
      start = {k[len("start_"):]: v for k, v in stats.items() if k.startswith("start_")}
      self.add(row, {k: v for k, v in stats.items() if not k.startswith("start_")})
      if start:
        self.add("Start (GPS prior)", start)
    if "corr" in pred:
      _, search = objective.bev_search(_objective_config(self.config), batch["satellite"].shape[1])
      conf = correlation_confidence(pred["corr"], search, self.config.objective.triplet_alpha)
      err = np.asarray(metrics.localisation_errors(rows["Ours"], true)["position"])
      self.confidence.append(conf[sample])
      self.errors.append(err[sample])

  @classmethod
  def pooled(cls, runs):
    out = super().pooled(runs)
    out.confidence = [c for run in runs for c in run.confidence]
    out.errors = [e for run in runs for e in run.errors]
    return out

  def result(self):
    out = super().result()
    conf, err = _gather_list(self.confidence), _gather_list(self.errors)
    if len(err):
      order = np.argsort(-conf)
      for f in self.confidence_fractions:
        top = err[order[:max(1, int(round(f * len(err))))]]
        out[f"Ours, {int(f * 100)} % most confident"] = {
            "position_median": float(np.median(top)),
            **{f"position_within_{r}m": float(np.mean(top < r)) for r in (1, 3, 5)},
            "confidence_min": float(conf[order[max(1, int(round(f * len(err)))) - 1]])}
    return out


def correlation_placement(camera0: np.ndarray, position: np.ndarray, yaw: float) -> np.ndarray:
  """(4, 4) the rigid move, about z, of a reconstruction placed by C (camera 0's pose `camera0`)
  to the correlation's placement: camera 0 at `position` (2,) with heading `yaw` (radians)."""
  T = np.asarray(camera0, np.float64)
  turn = yaw - geo.ground_pose(T)[2]
  c, s = math.cos(turn), math.sin(turn)
  place = np.eye(4)
  place[:2, :2] = [[c, -s], [s, c]]
  place[:2, 3] = np.asarray(position, np.float64) - place[:2, :2] @ T[:2, 3]
  return place


def correlation_confidence(corr: np.ndarray, search: bev.Search, alpha: float = 10.0,
                           radius_m: float = 2.0) -> np.ndarray:
  """(B, M, M) distance maps -> (B,) confidence in [0, 1] of each arg-min.

  The map as a distribution, p ∝ exp(-alpha d) (alpha as in the triplet loss, which trains d to
  separate the positive by that sharpness), and the confidence is its mass within radius_m of the
  arg-min: near 1 when one peak stands out, low when the map is flat or has rival peaks.
  """
  corr = np.asarray(corr, np.float64)
  B, M, _ = corr.shape
  logits = -alpha * corr.reshape(B, -1)
  p = np.exp(logits - logits.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  best = np.argmin(corr.reshape(B, -1), -1)
  r, c = np.divmod(np.arange(M * M), M)
  near = (r[None] - (best // M)[:, None]) ** 2 + (c[None] - (best % M)[:, None]) ** 2 <= (
      radius_m / search.meters_per_pixel) ** 2
  return (p * near).sum(-1)


PROTOCOLS = {p.name: p for p in (MonoDepth, VideoDepth, PointCloud, Localization, Ablation)}


# --------------------------------------------------------------------------------------------------
# Other methods' predictions from files


def load_prediction_files(config: ml_collections.ConfigDict) -> dict[str, dict[str, Any]]:
  """{method: {source: {index: {depth?, pose?}}}} from config.eval.baselines = {method: path}.

  A file is an .npz with `source` (M,) str names of config.eval_data entries, `index` (M,) record
  indices of that source, and `depth` (M, N, H, W) metric depth at the eval resolution and/or
  `pose` (M, 3) the query camera's (x, y, yaw) in the pipeline's satellite frame and/or `points`
  (M, N, H, W, 3) every pixel's point, metres, in any one frame per record (docs/evaluation.md).
  """
  known = sorted((config.get("eval_data") or {}).keys())
  out = {}
  for method, path in (config.eval.get("baselines") or {}).items():
    arrays = _read_npz(f"config.eval.baselines.{method}", path)
    if "index" not in arrays or "source" not in arrays:
      raise ValueError(f"{path}: a prediction file needs 'source' and 'index' arrays")
    keys = [k for k in ("depth", "pose", "points") if k in arrays]
    if not keys:
      raise ValueError(f"{path}: a prediction file needs 'depth', 'pose' and/or 'points'")
    m = len(arrays["index"])
    want = {"source": (m,), "index": (m,), "depth": (m, None, None, None), "pose": (m, 3),
            "points": (m, None, None, None, 3)}
    for k, shape in want.items():
      got = arrays.get(k)
      if got is not None and (got.ndim != len(shape) or any(
          w is not None and w != g for w, g in zip(shape, got.shape))):
        raise ValueError(f"{path}: '{k}' must be {shape} (None: any), got {got.shape}")
    for k in keys:  # as the pipeline refuses integer depth: a scale-free unit (mm) would pass
      if not np.issubdtype(arrays[k].dtype, np.floating):
        raise ValueError(f"{path}: '{k}' must be a float array (metres, radians), got "
                         f"{arrays[k].dtype}")
    for k in keys:  # a NaN would blank the row's means and still count in its deltas
      finite = np.isfinite(arrays[k]).all(axis=tuple(range(1, arrays[k].ndim)))
      if not finite.all():
        j = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{path}: '{k}' of record {int(arrays['index'][j])} of "
                         f"{str(arrays['source'][j])!r} is not finite ({int((~finite).sum())} "
                         "records are not): every value is scored, give each a number")
    unknown = sorted(set(map(str, arrays["source"])) - set(known))
    if unknown:
      raise ValueError(f"{path}: sources {unknown} are not in config.eval_data ({known})")
    table = {}
    for j, (src, idx) in enumerate(zip(arrays["source"], arrays["index"])):
      by_index = table.setdefault(str(src), {})
      if int(idx) in by_index:
        raise ValueError(f"{path}: record {int(idx)} of {str(src)!r} appears twice")
      by_index[int(idx)] = {k: arrays[k][j] for k in keys}
    out[method] = table
  return out


def _read_npz(field: str, path: str) -> dict[str, np.ndarray]:
  """Every array of the .npz at `path`; ValueError naming `field` and the path if it is none."""
  if not os.path.isfile(path):
    raise ValueError(f"{field} = {path!r}: no such file")
  try:  # the members are read here too: a zip cut short, or an object array, fails on them
    z = np.load(path, allow_pickle=False)
    if not isinstance(z, np.lib.npyio.NpzFile):
      z = None
    else:
      with z:
        arrays = {k: np.asarray(z[k]) for k in z.files}  # once: NpzFile reloads on every z[k]
  except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
    raise ValueError(f"{field} = {path!r}: not a prediction file (an .npz of np.savez): "
                     f"{e}") from None
  if z is None:
    raise ValueError(f"{field} = {path!r}: a prediction file is an .npz of named arrays "
                     f"(np.savez), not one array")
  return arrays


def _predictions_for(files: dict, config, source_name: str, num_records: int) -> dict:
  """{method: {index: entry}} of one source; a method that has this source must cover every
  record evaluated, at the eval resolution (a row over a subset would not compare)."""
  data = config.data
  depth = (int(data.num_views), *pipeline.image_size(data))
  want = {"depth": depth, "pose": (3,), "points": (*depth, 3)}
  extra = {}
  for method, table in files.items():
    by_index = table.get(source_name)
    if not by_index:
      continue
    path = config.eval.baselines[method]
    missing = sorted(set(range(num_records)) - set(by_index))
    if missing:
      raise ValueError(f"{path}: no prediction of {source_name!r} records {missing[:10]}"
                       f"{' ...' if len(missing) > 10 else ''} ({len(missing)} missing)")
    for key, value in next(iter(by_index.values())).items():
      if value.shape != want[key]:
        raise ValueError(f"{path}: each '{key}' must be {want[key]} (data.num_views, "
                         f"data.image_size), got {value.shape}")
    extra[method] = by_index
  return extra


def _file_rows(extra: dict, batch: dict, key: str) -> dict[str, np.ndarray]:
  """{"<method> (Pred)": (B, ...) its `key` for the batch's records}, methods that have `key`."""
  rows = {}
  for method, by_index in extra.items():
    if key in next(iter(by_index.values())):
      rows[f"{method} (Pred)"] = np.stack([by_index[int(i)][key] for i in batch["index"]])
  return rows


# --------------------------------------------------------------------------------------------------
# Hosts


def _gather(stats: dict) -> dict:
  """Every host's stats of one batch, stacked (satjax.metrics.merge sums or concatenates them)."""
  if jax.process_count() == 1:
    return stats
  from jax.experimental import multihost_utils
  return multihost_utils.process_allgather(stats)


def _gather_list(arrays: list[np.ndarray]) -> np.ndarray:
  """Every host's 1-D values, concatenated in host order (values of unequal count per host)."""
  flat = np.concatenate(arrays) if arrays else np.zeros((0,))
  if jax.process_count() == 1:
    return flat
  from jax.experimental import multihost_utils
  sizes = np.asarray(multihost_utils.process_allgather(np.int64(flat.size))).reshape(-1)
  padded = np.zeros(int(sizes.max()))
  padded[:flat.size] = flat
  got = np.asarray(multihost_utils.process_allgather(padded))  # (hosts, max size)
  return np.concatenate([g[:n] for g, n in zip(got, sizes)])


# --------------------------------------------------------------------------------------------------
# Running


def _objective_config(config) -> objective.ObjectiveConfig:
  from satjax import static_config
  return static_config.to_dataclass(objective.ObjectiveConfig, config.objective, "config.objective")


def evaluate(config: ml_collections.ConfigDict, params: Any, workdir: str,
             protocols: tuple[str, ...] | None = None, step: int | None = None,
             mesh: jax.sharding.Mesh | None = None,
             prediction_files: dict[str, dict[str, Any]] | None = None
             ) -> dict[str, dict[str, Any]]:
  """Runs `protocols` (default config.eval.protocols) on every config.eval_data source, and on
  each group of config.eval.pooled as one more block (its sources' samples together).

  params: the full parameters (trainable and frozen). prediction_files: what
  check_config(config, protocols, mesh) returned, where the caller checked already (else checked
  and read here). Writes DIR/eval/<protocol>.json (every number, per source and row; null where a
  number is not defined) and <protocol>.md (the table), and pictures under DIR/eval/pictures.
  Returns {protocol: {source: {row: {metric: value}}}}.
  """
  from satjax import static_config
  from satjax.data import sources as data_sources
  protocols = tuple(config.eval.protocols if protocols is None else protocols)
  mesh = sharding.make_mesh(tuple(config.mesh_shape)) if mesh is None else mesh
  files = (check_config(config, protocols, mesh) if prediction_files is None
           else prediction_files)
  pooled = _pooled_sources(config)
  model = static_config.to_dataclass(satmetric.SatMetricConfig, config.model, "config.model")
  obj = _objective_config(config)
  batch_sh = sharding.batch_sharding(mesh)
  predict = make_predict(model, obj, batch_sh, config.eval.max_depth or None)
  data_config = eval_data_config(config)
  max_samples = int(config.eval.get("max_samples", -1))
  out_dir = os.path.join(workdir, "eval")
  results: dict[str, dict[str, Any]] = {p: {} for p in protocols}
  runs_of = {}  # source -> {protocol: its run}, for the pooled blocks
  held = None  # params as predict reads them, from the first batch on
  for source_name, source in data_sources.eval_sources(config).items():
    if max_samples > 0:
      source = _First(source, max_samples)
    extra = _predictions_for(files, config, source_name, len(source))
    runs = {p: PROTOCOLS[p](config, extra) for p in protocols}
    pictures = None
    for host_batch in _host_batches(source_name, source, data_config):
      outs = {}  # view0_only -> this host's rows of the prediction
      for view0 in sorted({r.view0_only for r in runs.values()}):
        b = pipeline.make_global_batch(only_view_0(host_batch) if view0 else host_batch, batch_sh)
        held = held_for_inference(model, predict, params, b) if held is None else held
        outs[view0] = _host_rows(predict(held, b))
      update_runs(runs, host_batch, outs)
      if pictures is None:
        pictures = (host_batch, outs[min(outs)])  # all views where a protocol ran on them
    for name, run in runs.items():
      results[name][source_name] = run.result()
    runs_of[source_name] = runs
    if pictures is not None:  # (on every host or none: they read as many batches)
      folder = os.path.join(out_dir, "pictures", source_name)
      hosts.on_host_0(f"drawing the pictures in {folder}",
                      lambda: draw_pictures(folder, config, *pictures))
  for pool, members in pooled.items():
    for name in protocols:
      results[name][pool] = PROTOCOLS[name].pooled([runs_of[m][name] for m in members]).result()

  def write_tables():  # each whole or not at all: a sweep trusts the .json of a finished run
    os.makedirs(out_dir, exist_ok=True)
    for name in protocols:
      writer.write_whole(os.path.join(out_dir, f"{name}.json"), json.dumps(
          {"step": step, "results": _finite_or_none(results[name])}, indent=2, allow_nan=False))
      writer.write_whole(os.path.join(out_dir, f"{name}.md"), markdown_table(name, results[name]))

  hosts.on_host_0(f"writing the tables in {out_dir}", write_tables)
  return results


def update_runs(runs: dict[str, "_Protocol"], host_batch: dict, outs: dict[bool, dict]) -> None:
  """Every protocol's run updated with this host's batch and its prediction (outs: view0_only ->
  the prediction's rows), the point-cloud protocols sharing what they both measure."""
  for out in outs.values():
    out[SCENE_MEMOS] = {}
  for run in runs.values():
    run.update(host_batch, outs[run.view0_only])
  for out in outs.values():
    del out[SCENE_MEMOS]  # the batch's trees and normals, not kept with its pictures


def check_config(config: ml_collections.ConfigDict, protocols: tuple[str, ...],
                 mesh: jax.sharding.Mesh) -> dict[str, dict[str, Any]]:
  """What `evaluate` would refuse, raised (ValueError naming the field) before a checkpoint is
  read: a model to evaluate, known protocols, a batch the devices divide, pooled blocks, the
  other methods' prediction files (read whole: before training, not after it). Returns those
  files (`load_prediction_files`)."""
  if config.task != "metric":
    raise ValueError(f"config.task = {config.task!r}: only the metric model is evaluated (a "
                     "base is what a metric config's init.pi3_checkpoint takes)")
  if not protocols:
    raise ValueError(f"no protocol to run: config.eval.protocols is empty; name some (known: "
                     f"{sorted(PROTOCOLS)})")
  unknown = [p for p in protocols if p not in PROTOCOLS]
  if unknown:
    raise ValueError(f"unknown evaluation protocol(s) {unknown}; known: {sorted(PROTOCOLS)}")
  sharding.check_batch("eval.batch_size", config.eval.batch_size, mesh)
  _pooled_sources(config)
  return load_prediction_files(config)


def _pooled_sources(config: ml_collections.ConfigDict) -> dict[str, tuple[str, ...]]:
  """config.eval.pooled as {block name: its sources}, checked against config.eval_data."""
  known = list((config.get("eval_data") or {}).keys())
  pooled = {}
  for name, members in (config.eval.get("pooled") or {}).items():
    members = (members,) if isinstance(members, str) else tuple(map(str, members))
    if not members:  # `--config.eval.pooled.overall=()` turns a config's block off
      continue
    if name in known:
      raise ValueError(f"config.eval.pooled: {name!r} is also an eval_data source; pick another "
                       "name for the pooled block")
    unknown = [m for m in members if m not in known]
    if unknown or len(set(members)) < len(members):
      raise ValueError(f"config.eval.pooled.{name}: {list(members)} must name distinct "
                       f"eval_data sources ({known}); unknown: {unknown}")
    pooled[str(name)] = members
  return pooled


class _First:
  """The first n records of a source (config.eval.max_samples)."""

  def __init__(self, source, n: int):
    self.source, self.n = source, min(int(n), len(source))

  def __len__(self) -> int:
    return self.n

  def __getitem__(self, index: int):
    if not 0 <= index < self.n:
      raise IndexError(f"record {index} of the first {self.n}")
    return self.source[index]


def _host_batches(name: str, source, data_config):
  """This host's batches of `source` (numpy), every record once, then all-padding batches
  (sample_mask False) up to the count of the host with the most: the sharded predict and the
  stats gathers need every host at every batch. A record one host cannot read stops every host
  at that batch (the others would wait for it in the predict's collectives until JAX's
  coordinator aborts them, minutes later, without the reason). Asked before the first predict,
  this also sets up CPU hosts' gloo collectives before the predict compiles."""
  processes = jax.process_count()
  per_host = -(-len(source) // processes)  # host 0 has the most records
  count = -(-per_host // (data_config.batch_size // processes))
  # Under its name: the pipeline's errors name it (a bare source would be 'source').
  batches, last = iter(pipeline.build_dataset({name: source}, data_config)), None
  for _ in range(count):
    batch = hosts.together(lambda: next(batches, None), lambda failed: (
        f"eval source {name!r}: host(s) {failed} could not read a record of their shard (their "
        "log names it)"))
    if batch is None:
      if last is None:
        raise ValueError(f"eval source {name!r}: no readable sample on host {jax.process_index()}")
      batch = {**last, "sample_mask": np.zeros_like(last["sample_mask"])}
    batch.pop(pipeline.STATS_KEY, None)
    last = batch = {k: np.asarray(v) for k, v in batch.items()}
    yield batch


def _host_rows(pred: dict) -> dict:
  """This host's rows of a batch-sharded prediction as numpy, in its batch's order (on one
  process: all of them)."""
  def rows(x):
    shards = {s.index[0].start or 0: s.data for s in x.addressable_shards}
    return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)])
  return jax.tree.map(rows, pred)


def _finite_or_none(tree):
  """Results for JSON: nan / inf (nothing counted) become null."""
  if isinstance(tree, dict):
    return {k: _finite_or_none(v) for k, v in tree.items()}
  return tree if math.isfinite(tree) else None


# --------------------------------------------------------------------------------------------------
# Tables


COLUMN_NAMES = {
    "abs_rel": "AbsRel ↓", "sq_rel": "SqRel ↓", "rmse": "RMSE ↓", "log_rmse": "RMSE_log ↓",
    "delta_1.25": "δ<1.25 ↑", "delta_1.25^2": "δ<1.25² ↑", "delta_1.25^3": "δ<1.25³ ↑",
    "acc_mean": "Acc. mean ↓", "acc_median": "Acc. med. ↓", "comp_mean": "Comp. mean ↓",
    "comp_median": "Comp. med. ↓", "nc_mean": "N.C. mean ↑", "nc_median": "N.C. med. ↑",
    "position_mean": "Loc. mean (m) ↓", "position_median": "Loc. med. (m) ↓",
    "lateral_mean": "Lat. mean ↓", "lateral_median": "Lat. med. ↓",
    "longitudinal_mean": "Long. mean ↓", "longitudinal_median": "Long. med. ↓",
    "yaw_mean": "Yaw mean (°) ↓", "yaw_median": "Yaw med. (°) ↓",
    "position_within_1m": "R@1m ↑", "position_within_3m": "R@3m ↑", "position_within_5m": "R@5m ↑",
    "yaw_within_1deg": "R@1° ↑", "yaw_within_3deg": "R@3° ↑", "yaw_within_5deg": "R@5° ↑",
}
PERCENT = ("delta", "within")


def markdown_table(protocol: str, results: dict[str, dict[str, dict[str, float]]]) -> str:
  """The paper's layout: one block per source, rows as methods, the protocol's columns."""
  columns = PROTOCOLS[protocol].columns
  lines = [f"# {protocol}", ""]
  for source, rows in results.items():
    lines += [f"## {source}", "", "| | " + " | ".join(COLUMN_NAMES.get(c, c) for c in columns) +
              " |", "|---" * (len(columns) + 1) + "|"]
    for row, values in rows.items():
      if row == "scale error" or "most confident" in row or not any(c in values for c in columns):
        continue
      cells = []
      for c in columns:
        v = values.get(c, math.nan)
        cells.append("–" if not math.isfinite(v) else f"{100 * v:.2f}" if any(
            p in c for p in PERCENT) else f"{v:.4f}")
      lines.append(f"| {row} | " + " | ".join(cells) + " |")
    if "scale error" in rows:
      lines += ["", "Scale error, median |β/β̂ − 1|: " + "; ".join(
          f"{k} {v:.4f}" for k, v in rows["scale error"].items())]
    extra = [r for r in rows if "most confident" in r]
    if extra:
      lines += ["", "| recall by confidence | Loc. med. (m) | R@1m | R@3m | R@5m | min conf. |",
                "|---|---|---|---|---|---|"]
      for r in extra:
        v = rows[r]
        lines.append(f"| {r} | {v['position_median']:.3f} | {100 * v['position_within_1m']:.1f} "
                     f"| {100 * v['position_within_3m']:.1f} | {100 * v['position_within_5m']:.1f}"
                     f" | {v['confidence_min']:.3f} |")
    lines.append("")
  lines.append("Deltas and recalls in %; distances in metres.")
  return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# Pictures


def draw_pictures(folder: str, config, batch: dict, pred: dict, count: int = 4) -> None:
  """The localisation overlay (paper Fig. 1C / 5), depth panels, correlation maps and a point
  cloud (PLY + preview) of the first `count` samples of a batch."""
  os.makedirs(folder, exist_ok=True)
  m = float(config.data.meters_per_pixel)
  n = min(count, int(np.sum(batch["sample_mask"])))
  search = None
  if "corr" in pred:
    _, search = objective.bev_search(_objective_config(config), batch["satellite"].shape[1])
  for b in range(n):
    views = np.asarray(pred["view_mask"][b])  # the views the model saw (one, for mono_depth)
    pts = np.asarray(pred["points_sat"][b], np.float64)
    est = pred["pose"][b]
    if search is not None:  # the correlation's pose, and the points placed by it
      est = np.append(pred["position_corr"][b], pred["yaw_corr"][b])
      place = correlation_placement(pred["metric_camera_poses"][b, 0], est[:2], est[2])
      pts = pts @ place[:3, :3].T + place[:3, 3]
    # What Pi3 trusts (its own threshold for point clouds): the sky and the doubtful points go.
    keep = views[:, None, None] & trusted(pred["conf"][b])
    pts = np.where(keep[..., None], pts, np.nan)[views]
    cols = np.asarray(batch["images"][b])[views]
    fig = viz.localization_figure(np.asarray(batch["images"][b, 0]),
                                  np.asarray(batch["satellite"][b]), m, pts, cols,
                                  true_pose=np.asarray(batch["gps_true"][b]), est_pose=est,
                                  gps_pose=np.asarray(batch["gps_noisy"][b]),
                                  z_band=(config.objective.bev_z_min, config.objective.bev_z_max))
    viz.save_png(os.path.join(folder, f"sample{b}_localization.png"), fig)
    metric = pred["beta"][b] * (pred["local_points"][b, 0] + pred["delta_points"][b, 0])[..., 2]
    gt = np.asarray(batch["depth"][b, 0])
    if config.eval.max_depth:  # the truth the depth tables score, no farther
      gt = np.where(gt < config.eval.max_depth, gt, 0.0)
    viz.save_png(os.path.join(folder, f"sample{b}_depth.png"), viz.depth_panel(
        np.asarray(batch["images"][b, 0]), metric, gt))
    if search is not None:
      viz.save_png(os.path.join(folder, f"sample{b}_correlation.png"), viz.correlation_image(
          pred["corr"][b], search, np.asarray(batch["gps_true"][b, :2]), pred["position_corr"][b]))
    flat_pts, flat_cols = pts.reshape(-1, 3), cols.reshape(-1, 3)
    ok = np.isfinite(flat_pts).all(-1) & (np.linalg.norm(flat_pts[:, :2] - est[:2], axis=-1) < 60)
    viz.write_ply(os.path.join(folder, f"sample{b}_points.ply"), flat_pts[ok], flat_cols[ok])
    viz.save_png(os.path.join(folder, f"sample{b}_points.png"),
                 viz.render_points(flat_pts[ok], flat_cols[ok]))


def result_line(results: dict, wall_s: float) -> str:
  """One line of the headline numbers, from the first source's depth and localisation results:
  `RESULT scale_err_sat=... scale_err_nosat=... absrel_sat=... absrel_nosat=... absrel_gtscale=...
  loc_median_m=... yaw_median_deg=... wall_s=...` (nan where a protocol or row did not run; the
  localisation of a model without the satellite is its regression C)."""
  depth = results.get("video_depth") or results.get("mono_depth") or {}
  rows = next(iter(depth.values()), {})
  loc_rows = next(iter(results.get("localization", {}).values()), {})
  loc = loc_rows.get("Ours") or loc_rows.get("Ours (regression C)", {})  # no satellite: regression
  get = lambda row, key: rows.get(row, {}).get(key, math.nan)
  values = {"scale_err_sat": get("scale error", "Ours"),
            "scale_err_nosat": get("scale error", "w/o Sat"),
            "absrel_sat": get("Ours", "abs_rel"), "absrel_nosat": get("w/o Sat", "abs_rel"),
            "absrel_gtscale": get("Ours, GT scale", "abs_rel"),
            "loc_median_m": loc.get("position_median", math.nan),
            "yaw_median_deg": loc.get("yaw_median", math.nan), "wall_s": wall_s}
  return "RESULT " + " ".join(f"{k}={v:.4f}" for k, v in values.items())
