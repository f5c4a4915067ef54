"""What the synthetic world allows: localisation from the true geometry and ideal features, and,
with --workdir, how far a trained model's features and geometry fall short of it.

  python bench/localization_ceiling.py                 # 64 test_cross_area scenes, about a minute
  python bench/localization_ceiling.py --samples=16 --split=test_same_area
  python bench/localization_ceiling.py --workdir=runs/synthetic --config=configs/synthetic.py

No model: every ground pixel is placed at its true metric point (depth and camera), splatted into
the BEV exactly as the objective does (satjax.bev, camera 0 at the origin) and correlated with the
satellite patch; the decoded position is compared with the truth. Features are either the world's
semantic labels (one-hot, the same classes in both views: what an ideal learned feature could
reach) or the raw colours (facades and roofs differ, so colour matches only the ground). The
heading is the truth's, the GPS prior's (what the model's C_r is close to) or searched over
`--yaw_steps` angles within +-10 degrees of the prior (bev.search_yaw, as evaluation does; the
true points need no scale search, the run's rows below add it).
Rows differ by the BEV's height band: [-0.5, 3] m keeps the ground; a higher top adds the facades,
which the splat puts on the footprints' outlines, where the satellite sees the roofs.

With --workdir the second table crosses the run's own pieces with the ideal ones, on the same
scenes through the config's pipeline and the run's band: its learned features (f_ground, f_sat) or
the colours, on its predicted geometry (beta, C_r, the points; camera 0 at the decoded origin and
each point weighted as the objective splats) or on the true points, and the predicted shape at the
true scale beta_hat.
"""

import functools
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from ml_collections import config_flags

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script from anywhere
from satjax import (bev, evaluate, geometry, losses, objective, static_config,  # noqa: E402
                    trainer)
from satjax.data import pipeline, sources, synthetic  # noqa: E402
from satjax.models import satmetric  # noqa: E402

_SAMPLES = flags.DEFINE_integer("samples", 64, "scenes of the split")
_SPLIT = flags.DEFINE_enum("split", "test_cross_area", list(synthetic.SPLITS), "synthetic split")
_VIEWS = flags.DEFINE_integer("views", 2, "ground frames per scene (the demo's N)")
_TOPS = flags.DEFINE_list("z_max", ["3", "12"], "tops of the BEV height band, metres")
_YAW_STEPS = flags.DEFINE_integer("yaw_steps", 21, "headings of the yaw search")
_WORKDIR = flags.DEFINE_string("workdir", None, "a trained run: add the rows of its model")
_CONFIG = config_flags.DEFINE_config_file(
    "config", str(REPO / "configs" / "synthetic.py"), "the run's config file and overrides, as it "
    "was trained (--workdir)")


def _placed(tgt: dict, local: jax.Array, origin_xy: jax.Array) -> jax.Array:
  """(B, N, H, W, 3) camera-frame points at the true poses, less (B, 2) origin_xy: camera 0 at 0."""
  world = geometry.transform_points(tgt["gt_poses"], local)
  return world - jnp.concatenate([origin_xy, jnp.zeros_like(origin_xy[:, :1])], -1)[
      :, None, None, None]


def _true_points(tgt: dict) -> jax.Array:
  """The true points, camera 0 at the origin, NaN where the depth is unknown (the splat skips)."""
  placed = _placed(tgt, tgt["gt_local_points"], tgt["gps_true"][:, :2])
  return jnp.where(tgt["point_mask"][..., None], placed, jnp.nan)


def _features(s: dict, kind: str) -> tuple[np.ndarray, np.ndarray]:
  if kind == "labels":
    eye = np.eye(int(synthetic.TREE) + 1, dtype=np.float32)
    return eye[s["semantic"]], eye[s["satellite_semantic"]]
  mean = s["satellite"].mean((0, 1))  # without it, NCC would see the brightness only
  return s["images"] - mean, s["satellite"] - mean


@functools.partial(jax.jit, static_argnums=(5, 6))
def _search(f_ground, points, weights, f_sat, offsets, grid, search):
  return bev.search_yaw(f_ground, points, weights, f_sat, grid, search, offsets)


@functools.partial(jax.jit, static_argnums=(5, 6))
def _search_scale(f_ground, points, weights, f_sat, factors, grid, search, pivot):
  return bev.search_scale(f_ground, points, weights, f_sat, grid, search, factors, pivot)


def localise(samples: list[dict], kind: str, z_max: float, heading: str, yaw_steps: int) -> dict:
  """Median errors of the decoded camera-0 pose over the samples."""
  errors = {"position": [], "lateral": [], "longitudinal": [], "yaw": []}
  for s in samples:
    f_ground, f_sat = _features(s, kind)
    S = f_sat.shape[0]
    grid = bev.BevGrid(S, float(s["meters_per_pixel"]), -0.5, z_max)
    search = bev.make_search(grid, S)
    x, y, yaw = (float(v) for v in s["gps_true"])
    tgt = objective.targets({k: jnp.asarray(s[k])[None] for k in (
        "depth", "intrinsics", "cam_to_world", "gps_true")})
    error = 0.0 if heading == "true" else float(s["gps_noisy"][2]) - yaw  # start heading - truth
    points = bev.turn(_true_points(tgt), jnp.asarray([error]))
    offsets = np.zeros(1) if heading != "search" else np.radians(np.linspace(-10, 10, yaw_steps))
    _, position, turn = _search(jnp.asarray(f_ground)[None], points, None,
                                jnp.asarray(f_sat)[None], jnp.asarray(offsets, jnp.float32), grid,
                                search)
    d = np.asarray(position[0], np.float64) - (x, y)
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    errors["position"].append(np.hypot(*d))
    errors["longitudinal"].append(abs(d @ forward))
    errors["lateral"].append(abs(d @ (-forward[1], forward[0])))
    errors["yaw"].append(abs(np.degrees(error + float(turn[0]))))
  out = {k: float(np.median(v)) for k, v in errors.items()}
  out["within_3m"] = float(np.mean(np.asarray(errors["position"]) < 3.0))
  return out


def model_rows(workdir: str, config, num_samples: int, split: str, yaw_steps: int) -> dict:
  """The run's features and geometry against the ideal ones: {row: (median error, R@3m)}."""
  entry = config.eval_data[next(iter(config.eval_data))]
  if entry.kind != "synthetic":
    raise ValueError(f"--workdir: the config's first eval source is {entry.kind!r}; this bench "
                     "needs a run of the synthetic world")
  entry.args.update(split=split, num_samples=num_samples)
  params, _, _ = trainer.restore_for_eval(config, workdir)
  model = static_config.to_dataclass(satmetric.SatMetricConfig, config.model)
  obj = static_config.to_dataclass(objective.ObjectiveConfig, config.objective)

  @jax.jit
  def forward(params, batch):
    out = satmetric.forward(model, params, batch["images"], batch["satellite"], batch["gps_noisy"],
                            batch["view_mask"])
    tgt = objective.targets(batch)
    out["beta_hat"] = jax.vmap(losses.beta_hat)(out["local_points"], tgt["gt_local_points"], None,
                                                tgt["point_mask"])
    return out, tgt

  keys = ("images", "satellite", "gps_noisy", "gps_true", "view_mask", "sample_mask", "depth",
          "intrinsics", "cam_to_world")
  errors: dict[str, list] = {}
  data = evaluate.eval_data_config(config)
  for batch in pipeline.build_dataset(next(iter(sources.eval_sources(config).values())), data):
    b = {k: jnp.asarray(batch[k]) for k in keys}
    out, tgt = forward(params, b)
    B = b["images"].shape[0]
    S = b["satellite"].shape[1]
    grid, search = objective.bev_search(obj, S)
    true = b["gps_true"]
    true_points = _true_points(tgt)
    predicted = out["points_sat"] - jnp.concatenate(
        [out["C_t"][:, :2], jnp.zeros((B, 1))], -1)[:, None, None, None]  # as objective.predict
    at_true_scale = _placed(tgt, out["beta_hat"][:, None, None, None, None] * out["local_points"],
                            true[:, :2])
    real = jnp.broadcast_to(b["view_mask"][:, :, None, None], predicted.shape[:-1]).astype(
        jnp.float32)
    no_sky = real * tgt["point_mask"]
    confident = real * jax.nn.sigmoid(out["conf"][..., 0])  # Pi3's confidence as the weight
    as_trained = confident if obj.bev_confidence else real  # the objective's splat weights
    mean = b["satellite"].mean((1, 2))
    colours = (b["images"] - mean[:, None, None, None], b["satellite"] - mean[:, None, None])
    learned = (out["f_ground"], out["f_sat"])
    one = jnp.zeros(1)
    search_all = jnp.asarray(np.radians(np.linspace(-10, 10, yaw_steps)), jnp.float32)
    rows = {
        "learned | predicted": (learned, predicted, as_trained, one),
        "learned | predicted, yaw search": (learned, predicted, as_trained, search_all),
        "learned | true points, true heading": (learned, true_points, real, one),
        "colours | predicted": (colours, predicted, real, one),
        "colours | predicted, weighted by Pi3's confidence": (colours, predicted, confident, one),
        "colours | predicted, sky removed (true depth mask)": (colours, predicted, no_sky, one),
        "colours | predicted shape at beta_hat, true poses": (colours, at_true_scale, real, one),
    }
    keep = np.asarray(b["sample_mask"])
    positions = {}
    for row, ((f_ground, f_sat), points, weights, offsets) in rows.items():
      _, positions[row], turn = _search(f_ground, points, weights, f_sat, offsets, grid, search)
      if row == "learned | predicted, yaw search":  # then the scales, as evaluation does
        camera = jnp.concatenate([jnp.zeros((B, 2)), out["C_t"][:, 2:]], -1)
        _, positions["learned | predicted, yaw then scale search (evaluation)"], _ = _search_scale(
            f_ground, bev.turn(points, turn), weights, f_sat, objective.scale_factors(obj), grid,
            search, camera)
    for row, position in positions.items():
      e = np.linalg.norm(np.asarray(position) - np.asarray(true[:, :2]), axis=-1)[keep]
      errors.setdefault(row, []).extend(e.tolist())
  return {row: (float(np.median(e)), float(np.mean(np.asarray(e) < 3.0)))
          for row, e in errors.items()}


def main(argv):
  del argv
  settings = synthetic.SyntheticSettings(num_frames=_VIEWS.value)
  samples = [synthetic.sample(_SPLIT.value, i, 0, settings, noise="eval")
             for i in range(_SAMPLES.value)]
  print(f"{_SPLIT.value}, {len(samples)} scenes, N = {_VIEWS.value}, jax {jax.__version__} "
        f"{jax.devices()[0].platform}; errors are medians (m, degrees)\n")
  print("| features | band (m) | heading | position | lateral | longitudinal | R@3m | yaw |")
  print("|---|---|---|---|---|---|---|---|")
  for kind in ("labels", "colours"):
    for top in (float(t) for t in _TOPS.value):
      for heading in ("true", "prior", "search"):
        r = localise(samples, kind, top, heading, _YAW_STEPS.value)
        cells = [r[k] for k in ("position", "lateral", "longitudinal", "within_3m", "yaw")]
        print(f"| {kind} | [-0.5, {top:g}] | {heading} | "
              + " | ".join(f"{v:.2f}" for v in cells) + " |", flush=True)
  if _WORKDIR.value:
    print(f"\nThe run in {_WORKDIR.value}, the same scenes through its pipeline:\n")
    print("| features | geometry | position (m) | R@3m |")
    print("|---|---|---|---|")
    for row, (median, within) in model_rows(_WORKDIR.value, _CONFIG.value, _SAMPLES.value,
                                            _SPLIT.value, _YAW_STEPS.value).items():
      print(f"| {row} | {median:.2f} | {within:.2f} |", flush=True)


if __name__ == "__main__":
  app.run(main)
