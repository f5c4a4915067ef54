"""Data sources from a config: `{name: {kind, weight, args}}` blocks -> source objects.

A training config names its sources as data, e.g.

    config.train_data = {"kitti": {"kind": "kitti", "weight": 1.0,
                                   "args": {"root": "/data/KITTI", "split": "train"}}}

`kind` is one of KINDS, an explicit table from name to class (no string lookups elsewhere), `args`
the class's constructor arguments (see docs/datasets.md), `weight` the mixing proportion. A dataset
block whose `root` is empty takes `config.data_root` (the dataset configs' one folder for all their
splits). A missing dataset root stops the run before anything compiles, with what to get, from where
and where to put it.
"""

import inspect
import math
import os
from typing import Any

import jax
import ml_collections
import numpy as np

from satjax import static_config


def _synthetic():
  from satjax.data.synthetic import SyntheticSource
  return SyntheticSource


def _kitti():
  from satjax.data.kitti import CrossViewKitti
  return CrossViewKitti


def _oxford():
  from satjax.data.oxford import CrossViewOxford
  return CrossViewOxford


def _nuscenes():
  from satjax.data.nuscenes import NuScenesSource
  return NuScenesSource


KINDS = {"synthetic": _synthetic, "kitti": _kitti, "oxford": _oxford,  # kind: its class, imported
         "nuscenes": _nuscenes}                                          # when asked for

# What a user must fetch for each real dataset, and where it goes (docs/datasets.md has the layouts).
WHERE_TO_GET = {
    "kitti": "Cross-View KITTI: the KITTI raw 'synced+rectified' drives "
             "(https://www.cvlibs.net/datasets/kitti/raw_data.php) under <root>/raw_data/, the "
             "satellite tiles of Shi & Li (on request, see github.com/YujiaoShi/HighlyAccurate) "
             "under <root>/satmap/, and that repository's split lists under <root>/splits/",
    "oxford": "Cross-View Oxford RobotCar: the preprocessed stereo-centre frames and "
              "satellite_map_new.png of github.com/tudelft-iv/CrossViewMetricLocalization, with "
              "its list and yaw files, all in <root>/",
    "nuscenes": "nuScenes (https://www.nuscenes.org/download, v1.0-trainval) as released in <root>/, "
                "plus one north-up satellite tile per keyframe under <root>/satmap/ (not public: "
                "fetch your own, layout in docs/datasets.md)",
}


def make_source(kind: str, args: Any, where: str = "data source"):
  """The source of `kind` built with the constructor arguments `args`; a ValueError that names
  `where` (its config block) for an argument the constructor has not, lacks, or refuses."""
  if kind not in KINDS:
    raise ValueError(f"{where}: unknown data source kind {kind!r}; known: {sorted(KINDS)}")
  args = args.to_dict() if isinstance(args, ml_collections.ConfigDict) else dict(args)
  cls = KINDS[kind]()
  params = inspect.signature(cls).parameters
  known = [n for n, p in params.items() if p.kind != p.VAR_KEYWORD]
  unknown = sorted(set(args) - set(known))
  if unknown and len(known) == len(params):  # else a TypeError's traceback, naming no field
    raise ValueError(f"{where}.args: {cls.__name__} takes no {unknown}; it takes {known}")
  missing = [n for n, p in params.items() if p.default is p.empty and n not in args
             and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
  if missing:  # as well a TypeError naming no field
    raise ValueError(f"{where}.args: {cls.__name__} needs {missing}")
  if kind == "synthetic" and args.get("settings") is not None:
    from satjax.data import synthetic
    args["settings"] = static_config.to_dataclass(synthetic.SyntheticSettings, args["settings"])
  try:
    return cls(**args)
  except ValueError as e:
    try:  # the same type, so a caller's `except BadSampleError` still holds
      named = type(e)(f"{where}: {e}")
    except TypeError:  # a type of other arguments (UnicodeDecodeError: 5, from a split file)
      named = ValueError(f"{where}: {e}")
    raise named from e


def _blocks(config: ml_collections.ConfigDict, key: str) -> dict[str, Any]:
  blocks = config.get(key) or {}
  for name, block in blocks.items():
    if "kind" not in block:
      raise ValueError(f"config.{key}.{name} needs a 'kind' (one of {sorted(KINDS)})")
  return dict(blocks)


def source_args(config: ml_collections.ConfigDict, block: Any) -> dict[str, Any]:
  """A block's constructor arguments, an empty dataset `root` replaced by config.data_root."""
  args = block.get("args", {})
  args = args.to_dict() if isinstance(args, ml_collections.ConfigDict) else dict(args)
  if block["kind"] != "synthetic" and not args.get("root"):
    args["root"] = config.get("data_root") or ""
  return args


def check_paths(config: ml_collections.ConfigDict,
                data: tuple[str, ...] = ("train_data", "eval_data")) -> None:
  """Every dataset root (of the `data` blocks) and checkpoint a config names must exist; the error
  says what to get."""
  for key in data:
    for name, block in _blocks(config, key).items():
      root = source_args(config, block).get("root")
      if block["kind"] != "synthetic" and (not root or not os.path.exists(root)):
        shared = "data_root" in config and not block.get("args", {}).get("root")
        field = "data_root" if shared else f"{key}.{name}.args.root"
        raise FileNotFoundError(
            f"config.{field} = {root!r} does not exist. Get {WHERE_TO_GET[block['kind']]}, then "
            f"pass --config.{field}=<root>.")
  init = config.get("init", {})
  path = init.get("pi3_checkpoint")
  if path and not os.path.exists(path):
    relative = "" if os.path.isabs(path) else f" (relative to the current folder, {os.getcwd()})"
    raise FileNotFoundError(
        f"config.init.pi3_checkpoint = {path!r} does not exist{relative}. Download "
        "model.safetensors from https://huggingface.co/yyfz233/Pi3 (CC BY-NC 4.0) and pass "
        "--config.init.pi3_checkpoint=<its path> (or a folder that satjax.models.convert wrote).")


def check_trains(config: ml_collections.ConfigDict) -> None:
  """ValueError unless config.train_data names a source, each of a finite weight > 0 (train.py
  asks before the data's paths; grain's mixing would divide by zero or refuse without a name)."""
  blocks = _blocks(config, "train_data")
  if not blocks:
    raise ValueError("config.train_data names no source: this config trains nothing (an "
                     "`eval_on=` variant scores a run's checkpoint: give it to eval.py)")
  for name, block in blocks.items():
    weight = block.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not (
        math.isfinite(weight) and weight > 0):
      raise ValueError(f"config.train_data.{name}.weight must be a finite number > 0 (leave a "
                       f"source out to drop it), got {weight!r}")


def train_sources(config: ml_collections.ConfigDict) -> tuple[dict[str, Any], dict[str, float]]:
  """({name: source}, {name: weight}) of config.train_data."""
  check_trains(config)
  blocks = _blocks(config, "train_data")
  sources = {n: make_source(b["kind"], source_args(config, b), f"config.train_data.{n}")
             for n, b in blocks.items()}
  return sources, {n: float(b.get("weight", 1.0)) for n, b in blocks.items()}


def eval_sources(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """{name: source} of config.eval_data."""
  return {n: make_source(b["kind"], source_args(config, b), f"config.eval_data.{n}")
          for n, b in _blocks(config, "eval_data").items()}


def sum_over_hosts(value: int) -> int:
  """An integer counter summed over all processes (each host counts its own shard)."""
  if jax.process_count() == 1:
    return int(value)
  from jax.experimental import multihost_utils
  return int(np.sum(multihost_utils.process_allgather(np.int64(value))))
