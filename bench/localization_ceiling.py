"""What the synthetic world allows: localisation from the true geometry and ideal features.

  python bench/localization_ceiling.py                 # 64 test_cross_area scenes, about a minute
  python bench/localization_ceiling.py --samples=16 --split=test_same_area

No model: every ground pixel is placed at its true metric point (depth and camera), splatted into
the BEV exactly as the objective does (satjax.bev, camera 0 at the origin) and correlated with the
satellite patch; the decoded position is compared with the truth. Features are either the world's
semantic labels (one-hot, the same classes in both views: what an ideal learned feature could
reach) or the raw colours (facades and roofs differ, so colour matches only the ground). The
heading is the truth's, the GPS prior's (what the model's C_r is close to) or searched over
`--yaw_steps` angles within +-10 degrees of the prior (bev.search_yaw, what evaluation does).
Rows differ by the BEV's height band: [-0.5, 3] m keeps the ground; a higher top adds the facades,
which the splat puts on the footprints' outlines, where the satellite sees the roofs.
"""

import functools
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from satjax import bev  # noqa: E402
from satjax.data import synthetic  # noqa: E402

_SAMPLES = flags.DEFINE_integer("samples", 64, "scenes of the split")
_SPLIT = flags.DEFINE_enum("split", "test_cross_area", list(synthetic.SPLITS), "synthetic split")
_VIEWS = flags.DEFINE_integer("views", 2, "ground frames per scene (the demo's N)")
_TOPS = flags.DEFINE_list("z_max", ["3", "12"], "tops of the BEV height band, metres")
_YAW_STEPS = flags.DEFINE_integer("yaw_steps", 21, "headings of the yaw search")


def _true_points(s: dict) -> np.ndarray:
  """(N, H, W, 3) metric points in the satellite frame, NaN where the depth is unknown."""
  N, H, W = s["depth"].shape
  K = s["intrinsics"][0]
  u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
  rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
  cam = rays[None] * s["depth"][..., None]
  c2w = s["cam_to_world"]
  world = np.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]
  return np.where((s["depth"] > 0)[..., None], world, np.nan)


def _features(s: dict, kind: str) -> tuple[np.ndarray, np.ndarray]:
  if kind == "labels":
    eye = np.eye(int(synthetic.TREE) + 1, dtype=np.float32)
    return eye[s["semantic"]], eye[s["satellite_semantic"]]
  mean = s["satellite"].mean((0, 1))  # no mean removal, NCC would see the brightness only
  return s["images"] - mean, s["satellite"] - mean


@functools.partial(jax.jit, static_argnums=(4, 5))
def _search(f_ground, points, f_sat, offsets, grid, search):
  return bev.search_yaw(f_ground, points, None, f_sat, grid, search, offsets)


def localise(samples: list[dict], kind: str, z_max: float, heading: str, yaw_steps: int) -> dict:
  """Median errors of the decoded camera-0 pose over the samples."""
  errors = {"position": [], "lateral": [], "longitudinal": [], "yaw": []}
  for s in samples:
    f_ground, f_sat = _features(s, kind)
    S = f_sat.shape[0]
    grid = bev.BevGrid(S, float(s["meters_per_pixel"]), -0.5, z_max)
    search = bev.make_search(grid, S)
    x, y, yaw = (float(v) for v in s["gps_true"])
    centred = _true_points(s) - np.array([x, y, 0.0])
    error = 0.0 if heading == "true" else float(s["gps_noisy"][2]) - yaw  # start heading - truth
    points = bev.turn(jnp.asarray(centred, jnp.float32)[None], jnp.asarray([error]))
    offsets = np.zeros(1) if heading != "search" else np.radians(np.linspace(-10, 10, yaw_steps))
    _, position, turn = _search(jnp.asarray(f_ground)[None], points, jnp.asarray(f_sat)[None],
                                jnp.asarray(offsets, jnp.float32), grid, search)
    d = np.asarray(position[0], np.float64) - (x, y)
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    errors["position"].append(np.hypot(*d))
    errors["longitudinal"].append(abs(d @ forward))
    errors["lateral"].append(abs(d @ (-forward[1], forward[0])))
    errors["yaw"].append(abs(np.degrees(error + float(turn[0]))))
  out = {k: float(np.median(v)) for k, v in errors.items()}
  out["within_3m"] = float(np.mean(np.asarray(errors["position"]) < 3.0))
  return out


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


if __name__ == "__main__":
  app.run(main)
