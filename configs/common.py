"""The blocks every training config composes: each library module's own default_config().

Configs are code (`get_config(arg)`); this module only assembles the shared skeleton and parses the
`:key=value,...` argument. Nothing here is inherited: a config calls `skeleton(...)` and sets what is
its own.
"""

import ml_collections

from satjax import objective, optim, static_config
from satjax.data import pipeline
from satjax.models import satmetric


def parse_arg(arg: str | None, **defaults):
  """'variant=tiny,ablation=nosat' -> ConfigDict of defaults overridden. A default that is a tuple
  lists the key's choices, its first the default. A bare word sets the bool key of that name to
  True ('smoke'), else it is the value of the first key ('base' means variant=base). An unknown
  key or choice is an error naming the known ones."""
  choices = {k: v for k, v in defaults.items() if isinstance(v, tuple)}
  defaults = {k: v[0] if k in choices else v for k, v in defaults.items()}
  out = ml_collections.ConfigDict(defaults)
  if not arg:
    return out
  first = next(iter(defaults)) if defaults else None
  words = [k for k, v in defaults.items() if isinstance(v, bool)]
  for part in arg.split(","):
    key, sep, value = part.partition("=")
    if not sep:
      key, value = (part, "true") if part in words else (first, part)
    if key not in defaults:
      raise ValueError(f"unknown config argument {key!r}; known: {sorted(defaults)}")
    if key in choices and value not in choices[key]:
      raise ValueError(f"unknown config argument {part!r}: {key} is one of "
                       f"{', '.join(choices[key])}" + (f"; the bare words are {', '.join(words)}"
                                                        if words else ""))
    out[key] = type(defaults[key])(value) if not isinstance(defaults[key], bool) else (
        value.lower() in ("1", "true", "yes"))
  return out


def skeleton(model: satmetric.SatMetricConfig) -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = "metric"  # "metric": the paper's model; "base": the Pi3 base with Pi3's own loss
  c.seed = 0
  c.data = pipeline.default_config()
  c.train_data = ml_collections.ConfigDict()  # {name: {kind, weight, args}}, see satjax.data.sources
  c.eval_data = ml_collections.ConfigDict()
  c.model = static_config.to_config(model)
  c.objective = objective.default_config()
  c.objective.meters_per_pixel = c.data.get_ref("meters_per_pixel")  # the BEV grid is the patch's
  c.optim = optim.default_config()
  c.init = ml_collections.ConfigDict({"pi3_checkpoint": ""})  # "" = random init (tests, smoke runs)
  c.total_steps = -1  # -1: one pass over the training sources (their `epochs` included)
  c.log_every_steps = 50
  c.eval_every_steps = 0  # 0: evaluate at the end only
  c.checkpoint = ml_collections.ConfigDict({"every_steps": 1000, "keep": 2})
  c.mesh_shape = (-1, 1)  # (data, fsdp); -1 takes the remaining devices
  c.sharding_rules = ((r".*", "fsdp"),)  # (regex over param paths, "fsdp" | "replicated")
  c.eval = ml_collections.ConfigDict({
      "protocols": ("localization",),  # see satjax.evaluate.PROTOCOLS
      "batch_size": 8,
      "max_samples": -1,  # per eval source; -1: all
      "max_depth": 80.0,  # depth metrics count 0 < gt < max_depth (0: no cap)
      "icp_threshold": 0.1,  # point clouds: ICP correspondence distance, metres (Pi3's protocol)
      "pointcloud_max_points": 0,  # 0: every valid point (Pi3's protocol); else a seeded subset
      "baselines": {},  # {method: .npz of its predictions} (docs/evaluation.md)
      "pooled": {},  # {name: eval_data sources}: every protocol also over their samples together
      "result_line": False,  # print the one-line RESULT summary after the final evaluation
  })
  return c


def evaluate_on(config: ml_collections.ConfigDict, other: ml_collections.ConfigDict,
                protocols: tuple[str, ...]) -> None:
  """The paper's cross-dataset evaluation: eval.py on this config's run scores the eval splits of
  `other` (another dataset's config) with `protocols`. The model and its satellite patch stay the
  run's; the images come at the other's size, their whole frame as its own runs see them (a
  centre crop to this run's aspect would score 55 % of KITTI's columns, 54 % of nuScenes' rows),
  and depth counts to the other's cap. Such a config trains nothing: its train_data is empty."""
  config.train_data = ml_collections.ConfigDict()
  config.eval_data = other.eval_data
  config.data_root = other.data_root
  config.data.image_size = other.data.image_size
  config.eval.max_depth = other.eval.max_depth
  config.eval.protocols = protocols


def ablate(config: ml_collections.ConfigDict, ablation: str) -> None:
  """The paper's Table 6 switches: '' (full), 'nosat' (w/o Sat), 'nocorrection' (w/o Correction)."""
  if ablation == "nosat":
    config.model.use_satellite = False
    config.model.ground_only_baseline = False  # the model is that baseline already
  elif ablation == "nocorrection":
    config.model.use_correction = False
  elif ablation:
    raise ValueError(f"unknown ablation {ablation!r}; known: '', 'nosat', 'nocorrection'")
