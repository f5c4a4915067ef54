"""The optimiser as data: parameter groups by regex, training stages, one AdamW schedule per group.

The config holds an ordered list of (regex over 'a/b/c' parameter paths, group); the first match
wins, and a leaf no regex matches is an error naming it. The group "frozen" is never trained: its
leaves are left out of the optimiser and passed to the train step as a separate, undonated argument.
Every other group belongs to one stage; the stages split `total_steps` by fractions, in order:

    stages = (("stage1", 0.8), ("stage2", 0.2))      # the paper: 80 epochs, then 20
    groups = {"metric": {stage: "stage1", ...}, "correction": {stage: "stage2", ...}}

Outside its stage a group's update is masked to zero and its Adam state is left untouched
(`optax.transforms.conditionally_mask`), so a group idle so far starts its stage with zero moments,
a fresh bias correction, and its own warmup + cosine schedule counted from the stage's first step.
The train step differentiates only the groups of the current stage (`live_groups`), so in stage 2
the stage-1 groups cost no gradient work, and its optimiser (`make_optimizer(..., stage=)`) knows
the stage when traced, so nothing branches at run time. Gradients are clipped by their global norm
first, the in-run baseline's by its own (CLIPPED_APART).
"""

import dataclasses
import re
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import traverse_util

from satjax import static_config

FROZEN = "frozen"


@dataclasses.dataclass(frozen=True)
class GroupConfig:
  stage: str
  learning_rate: float = 1e-4
  warmup_fraction: float = 0.05      # of the stage's steps
  final_lr_fraction: float = 0.01    # of the peak, at the stage's end (cosine)
  weight_decay: float = 0.05         # decoupled (AdamW), on Dense/Conv kernels only (no biases,
                                     # norms, LayerScale, tokens or position embeddings)


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  stages: tuple[tuple[str, float], ...] = (("stage1", 0.8), ("stage2", 0.2))
  groups: tuple[tuple[str, GroupConfig], ...] = (  # sorted by name
      ("clone", GroupConfig("stage1", learning_rate=1e-5)),  # the pretrained satellite clone
      ("correction", GroupConfig("stage2")),
      ("metric", GroupConfig("stage1")))
  param_groups: tuple[tuple[str, str], ...] = (
      (r"^ground/", FROZEN),
      (r"^satellite/", "clone"),
      # F~_G's own part of the fusion (its last ground update, its norm): only D_dX reads it.
      (r"^(correction_head/|fusion/(layers_\d+/)?correction_)", "correction"),
      (r"^(fusion|beta_head|offset_head|align|baseline)/", "metric"),
  )
  clip_norm: float = 1.0
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8


def default_config() -> ml_collections.ConfigDict:
  """The `optim` block of a training config: param_groups, stages and groups as ConfigDict data."""
  cfg = OptimConfig()
  d = dataclasses.asdict(dataclasses.replace(cfg, groups=()))
  d["groups"] = {k: dataclasses.asdict(g) for k, g in cfg.groups}
  return ml_collections.ConfigDict(d)


def from_config(config: ml_collections.ConfigDict) -> OptimConfig:
  """The OptimConfig of an `optim` block (groups given as a {name: {...}} ConfigDict)."""
  d = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else dict(config)
  groups = tuple(sorted((k, static_config.to_dataclass(GroupConfig, v))
                        for k, v in d.pop("groups").items()))
  cfg = static_config.to_dataclass(OptimConfig, d)
  cfg = dataclasses.replace(cfg, groups=groups)
  check(cfg)
  return cfg


def check(cfg: OptimConfig) -> None:
  stage_names = [s for s, _ in cfg.stages]
  if len(set(stage_names)) != len(stage_names) or not stage_names:
    raise ValueError(f"optim.stages must name distinct stages, got {cfg.stages}")
  total = sum(f for _, f in cfg.stages)
  if not np.isclose(total, 1.0) or min(f for _, f in cfg.stages) < 0:
    raise ValueError(f"optim.stages fractions must be >= 0 and sum to 1, got {cfg.stages}")
  groups = dict(cfg.groups)
  for name, g in cfg.groups:
    if g.stage not in stage_names:
      raise ValueError(f"optim group {name!r} trains in stage {g.stage!r}, which optim.stages "
                       f"does not have ({stage_names})")
  for regex, group in cfg.param_groups:
    re.compile(regex)
    if group != FROZEN and group not in groups:
      raise ValueError(f"optim.param_groups maps {regex!r} to group {group!r}, which optim.groups "
                       f"does not define ({sorted(groups)} or {FROZEN!r})")


# --------------------------------------------------------------------------------------------------
# Parameter groups


def flat(tree: Any) -> dict[str, Any]:
  """{'a/b/c': leaf} of a nested dict."""
  return traverse_util.flatten_dict(tree, sep="/")


def unflat(flat_tree: dict[str, Any]) -> Any:
  return traverse_util.unflatten_dict(flat_tree, sep="/")


def group_labels(cfg: OptimConfig, params: Any) -> dict[str, str]:
  """{path: group} for every leaf; the first matching regex wins; unmatched leaves are an error."""
  rules = [(re.compile(r), g) for r, g in cfg.param_groups]
  labels, unmatched = {}, []
  for path in flat(params):
    group = next((g for r, g in rules if r.search(path)), None)
    if group is None:
      unmatched.append(path)
    labels[path] = group
  if unmatched:
    raise ValueError(f"{len(unmatched)} parameters match no regex of optim.param_groups, e.g. "
                     f"{unmatched[:5]}; add a rule (first match wins, group {FROZEN!r} freezes)")
  return labels


def split(params: Any, labels: dict[str, str], groups: Sequence[str]) -> tuple[Any, Any]:
  """(the leaves whose group is in `groups`, the rest), as two nested dicts."""
  inside, outside = {}, {}
  for path, leaf in flat(params).items():
    (inside if labels[path] in groups else outside)[path] = leaf
  return unflat(inside), unflat(outside)


def merge(*trees: Any) -> Any:
  out = {}
  for tree in trees:
    out.update(flat(tree))
  return unflat(out)


def describe(params: Any, labels: dict[str, str]) -> str:
  """One line per group: leaves and parameter count, for the log."""
  counts: dict[str, list[int]] = {}
  for path, leaf in flat(params).items():
    c = counts.setdefault(labels[path], [0, 0])
    c[0] += 1
    c[1] += int(np.prod(leaf.shape))
  return "\n".join(f"  {g:<12} {n:>5} leaves {size / 1e6:10.3f} M params"
                   for g, (n, size) in sorted(counts.items()))


# --------------------------------------------------------------------------------------------------
# Stages and schedules


def stage_bounds(cfg: OptimConfig, total_steps: int) -> dict[str, tuple[int, int]]:
  """{stage: [start, end)} in steps; the fractions are rounded so the stages tile total_steps."""
  bounds, start, acc = {}, 0, 0.0
  for name, fraction in cfg.stages:
    acc += fraction
    end = int(round(acc * total_steps))
    bounds[name] = (start, end)
    start = end
  return bounds


def stage_at(cfg: OptimConfig, total_steps: int, step: int) -> str:
  """The stage that trains at `step` (the last one from total_steps on)."""
  for name, (start, end) in stage_bounds(cfg, total_steps).items():
    if start <= step < end:
      return name
  return cfg.stages[-1][0]


def live_groups(cfg: OptimConfig, stage: str) -> tuple[str, ...]:
  return tuple(name for name, g in cfg.groups if g.stage == stage)


def group_schedule(g: GroupConfig, stage_steps: int) -> optax.Schedule:
  """Learning rate against the group's own update count (0 at its stage's first step)."""
  steps = max(int(stage_steps), 1)
  warmup = min(max(int(round(g.warmup_fraction * steps)), 1), steps)
  # Linear from peak / warmup (so a stage's first step already learns) to the peak, then cosine;
  # decay_steps counts the warmup too, and the cosine needs at least one step of its own.
  return optax.warmup_cosine_decay_schedule(g.learning_rate / warmup, g.learning_rate, warmup,
                                            max(steps, warmup + 1),
                                            g.learning_rate * g.final_lr_fraction)


def learning_rates(cfg: OptimConfig, total_steps: int, step) -> dict[str, jax.Array]:
  """{group: learning rate applied at global `step`} (0 outside the group's stage), for logging."""
  bounds = stage_bounds(cfg, total_steps)
  out = {}
  for name, g in cfg.groups:
    start, end = bounds[g.stage]
    lr = group_schedule(g, end - start)(jnp.maximum(step - start, 0))
    out[name] = jnp.where((step >= start) & (step < end), lr, 0.0)
  return out


def _decay_mask(params: Any) -> Any:
  # Kernels only, as ViT fine-tuning does: the cls/register tokens and the position embedding are
  # 2+-D too, but decaying them pulls learned positions and tokens towards zero.
  return jax.tree_util.tree_map_with_path(
      lambda path, p: getattr(path[-1], "key", None) == "kernel", params)


# Top-level params trained beside the model, on a loss of their own: the in-run "w/o Sat" baseline
# (SatMetricConfig.ground_only_baseline). Clipped by their own norm, so the model steps as it would
# without them.
CLIPPED_APART = ("baseline",)


def clip_by_global_norm(max_norm: float,
                        apart: Sequence[str] = ()) -> optax.GradientTransformation:
  """Scales the updates by min(1, max_norm / their global norm); `apart` names top-level subtrees
  scaled by their own norm instead of sharing the rest's.

  What optax.clip_by_global_norm does, as one multiply by a scalar: XLA fuses that into each of
  its consumers (Adam's two moments), where optax's divide-then-select is computed once and held,
  a second gradient-sized buffer in the train step (bench/RESULTS.md, "Train step").
  """
  def clip(tree):
    scale = jnp.minimum(1.0, max_norm / optax.tree.norm(tree))
    return jax.tree.map(lambda u: u * scale.astype(u.dtype), tree)

  def update(updates, state, params=None):
    del params
    own = {k: clip(updates[k]) for k in apart if k in updates}
    rest = {k: v for k, v in updates.items() if k not in own}
    return {**(clip(rest) if rest else {}), **own}, state

  return optax.GradientTransformation(optax.init_empty_state, update)


def make_optimizer(cfg: OptimConfig, labels: dict[str, str], total_steps: int,
                   stage: str | None = None) -> optax.GradientTransformation:
  """Clip by global norm, then AdamW per group, each masked outside its stage.

  Takes the trainable params only (every leaf not in group "frozen"); `labels` from group_labels.
  With `stage` the masks are that stage's, fixed when traced: an update at a step of `stage` is
  the one without it, but no group's update sits in a run-time branch, whose outputs XLA holds
  apart from the parameters (another trainable-sized buffer), so every live leaf is updated in
  place. The state is the same either way.
  """
  bounds = stage_bounds(cfg, total_steps)
  transforms = {}
  for name, g in cfg.groups:
    start, end = bounds[g.stage]
    adamw = optax.adamw(group_schedule(g, end - start), cfg.b1, cfg.b2, cfg.eps,
                        weight_decay=g.weight_decay, mask=_decay_mask)
    if stage is None:
      in_stage = lambda count, start=start, end=end: (count >= start) & (count < end)
    else:
      in_stage = lambda count, live=g.stage == stage: live
    transforms[name] = optax.transforms.conditionally_mask(adamw, in_stage)
  trainable = {path: label for path, label in labels.items() if label != FROZEN}
  return optax.chain(clip_by_global_norm(cfg.clip_norm, CLIPPED_APART),
                     optax.partition(transforms, unflat(trainable)))
