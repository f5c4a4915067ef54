"""satjax.optim: parameter groups by regex, stage bounds, per-group schedules and masked updates."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from satjax import optim


def _params():
  return {"ground": {"w": jnp.ones((2, 2))}, "satellite": {"k": jnp.ones((3, 2))},
          "fusion": {"kernel": jnp.ones((3, 3)), "bias": jnp.ones(3)},
          "correction_head": {"proj": {"kernel": jnp.ones((3, 2))}}}


def test_first_matching_regex_wins_and_unmatched_leaves_are_named():
  cfg = optim.OptimConfig()
  labels = optim.group_labels(cfg, _params())
  assert labels == {"ground/w": "frozen", "satellite/k": "clone", "fusion/kernel": "metric",
                    "fusion/bias": "metric", "correction_head/proj/kernel": "correction"}
  # First match wins: a catch-all first would freeze everything.
  everything = dataclasses.replace(cfg, param_groups=((r".*", "frozen"),) + cfg.param_groups)
  assert set(optim.group_labels(everything, _params()).values()) == {"frozen"}
  with pytest.raises(ValueError, match="mystery/x"):
    optim.group_labels(cfg, {**_params(), "mystery": {"x": jnp.ones(2)}})
  text = optim.describe(_params(), labels)
  assert "frozen" in text and "metric" in text


def test_split_and_merge_round_trip():
  params = _params()
  labels = optim.group_labels(optim.OptimConfig(), params)
  live, rest = optim.split(params, labels, ("metric",))
  assert set(optim.flat(live)) == {"fusion/kernel", "fusion/bias"}
  merged = optim.merge(live, rest)
  assert jax.tree.structure(merged) == jax.tree.structure(params)


def test_stage_bounds_tile_the_run_under_any_length():
  cfg = optim.OptimConfig()
  for total in (1, 7, 20, 1000):
    bounds = optim.stage_bounds(cfg, total)
    assert bounds["stage1"][0] == 0 and bounds["stage2"][1] == total
    assert bounds["stage1"][1] == bounds["stage2"][0]
  assert optim.stage_bounds(cfg, 20) == {"stage1": (0, 16), "stage2": (16, 20)}
  assert optim.stage_at(cfg, 20, 15) == "stage1" and optim.stage_at(cfg, 20, 16) == "stage2"
  assert optim.live_groups(cfg, "stage1") == ("clone", "metric")


def test_groups_update_only_in_their_stage_with_fresh_moments_and_schedule():
  cfg = optim.OptimConfig()
  params = _params()
  labels = optim.group_labels(cfg, params)
  trainable, _ = optim.split(params, labels, [g for g, _ in cfg.groups])
  total = 10  # stage1 [0, 8), stage2 [8, 10)
  tx = optim.make_optimizer(cfg, labels, total)
  state = tx.init(trainable)
  grads = jax.tree.map(jnp.ones_like, trainable)  # every group gets a gradient every step
  history = []
  for step in range(total):
    updates, state = tx.update(grads, state, trainable)
    history.append(optim.flat(updates))
    trainable = optax.apply_updates(trainable, updates)
  corr, fus = "correction_head/proj/kernel", "fusion/kernel"
  # The stage-2 group does not move in stage 1 and the stage-1 groups not in stage 2.
  assert all(float(jnp.abs(h[corr]).max()) == 0 for h in history[:8])
  assert all(float(jnp.abs(h[fus]).max()) == 0 for h in history[8:])
  # Each stage opens with its own warmup and a fresh Adam: the stage's first update is
  # lr (1 + weight_decay * param), bias-corrected m / sqrt(v) = 1 rather than a stale moment's,
  # plus the decoupled decay of the untouched kernel (= 1); lr is the warmup's first value.
  g = dict(cfg.groups)["correction"]
  lr8 = float(optim.learning_rates(cfg, total, 8)["correction"])
  assert lr8 == pytest.approx(g.learning_rate, rel=1e-6)  # a one-step warmup starts at the peak
  np.testing.assert_allclose(np.abs(np.asarray(history[8][corr])), lr8 * (1 + g.weight_decay),
                             rtol=1e-4)
  # A longer warmup rises linearly from peak / warmup to the peak, then decays by a cosine.
  sched = optim.group_schedule(optim.GroupConfig("stage1", 1.0, warmup_fraction=0.25,
                                                 final_lr_fraction=0.1), 100)
  warm = lambda t: 1 / 25 + (1 - 1 / 25) * t / 25  # 25 warmup steps
  np.testing.assert_allclose([float(sched(t)) for t in (0, 12, 25, 100)],
                             [warm(0), warm(12), 1.0, 0.1], rtol=1e-5)
  rates = [optim.learning_rates(cfg, total, s) for s in range(total)]
  assert all(float(r["correction"]) == 0 for r in rates[:8])
  assert all(float(r["metric"]) == 0 for r in rates[8:])


def test_a_stages_optimizer_is_the_runs_at_that_stages_steps():
  """make_optimizer(..., stage) (each stage's train step has its own) gives the updates and state
  the run's optimizer gives at every step of that stage, to the bit, across a stage change, and
  its compiled update branches on nothing (the run's has a conditional per group)."""
  cfg = optim.OptimConfig()
  params = _params()
  labels = optim.group_labels(cfg, params)
  trainable, _ = optim.split(params, labels, [g for g, _ in cfg.groups])
  total = 10
  run = optim.make_optimizer(cfg, labels, total)
  per_stage = {s: optim.make_optimizer(cfg, labels, total, s) for s, _ in cfg.stages}
  state = staged = run.init(trainable)
  keys = iter(jax.random.split(jax.random.key(0), total))
  for step in range(total):
    grads = jax.tree.map(lambda p, k=next(keys): jax.random.normal(k, p.shape), trainable)
    updates, state = run.update(grads, state, trainable)
    updates_s, staged = per_stage[optim.stage_at(cfg, total, step)].update(grads, staged, trainable)
    jax.tree.map(np.testing.assert_array_equal, (updates_s, staged), (updates, state))
    trainable = optax.apply_updates(trainable, updates)
  compiled = lambda tx: jax.jit(tx.update).lower(grads, state, trainable).compile().as_text()
  assert " conditional(" in compiled(run)
  assert not any(" conditional(" in compiled(tx) for tx in per_stage.values())


def test_clip_by_global_norm_is_optaxs():
  """Below the limit the updates pass unchanged; above it they are scaled to the limit's norm,
  as optax.clip_by_global_norm (to rounding: a multiply where optax divides)."""
  grads = {"a": jnp.arange(6.0).reshape(2, 3), "b": -jnp.ones(4)}
  for max_norm in (100.0, 2.0):
    ours, _ = optim.clip_by_global_norm(max_norm).update(grads, optax.EmptyState())
    theirs, _ = optax.clip_by_global_norm(max_norm).update(grads, optax.EmptyState())
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6), ours, theirs)
    norm = float(optax.tree.norm(ours))
    assert norm == pytest.approx(min(max_norm, float(optax.tree.norm(grads))), rel=1e-6)
  ours, _ = optim.clip_by_global_norm(100.0).update(grads, optax.EmptyState())
  jax.tree.map(np.testing.assert_array_equal, ours, grads)


def test_the_in_run_baseline_is_clipped_apart_from_the_model():
  """With the "w/o Sat" baseline trained beside it, the model's updates are those of a run
  without it, while clipping acts (the baseline's loss trains only the baseline's params)."""
  cfg = optim.OptimConfig(clip_norm=0.5)
  params = {"fusion": {"w": jnp.ones((3, 2))}, "beta_head": {"w": jnp.ones((2, 2))},
            "baseline": {"fusion": {"w": jnp.ones((3, 2))}}}
  alone = {k: v for k, v in params.items() if k != "baseline"}
  keys = jax.random.split(jax.random.key(0), 3)
  grads = [jax.tree.map(lambda p, k=k: jax.random.normal(k, p.shape) * 3.0 ** i, params)
           for i, k in enumerate(keys)]  # Adam is blind to one scale, not to a varying one

  def updates(tree):
    tx = optim.make_optimizer(cfg, optim.group_labels(cfg, tree), total_steps=10)
    state, out = tx.init(tree), []
    for g in grads:
      update, state = tx.update({k: g[k] for k in tree}, state, tree)
      out.append({k: update[k] for k in alone})
    return out

  jax.tree.map(np.testing.assert_array_equal, updates(params), updates(alone))
  clipped, _ = optim.clip_by_global_norm(cfg.clip_norm, optim.CLIPPED_APART).update(
      grads[2], optax.EmptyState())
  for part in ({k: clipped[k] for k in alone}, clipped["baseline"]):
    assert float(optax.tree.norm(part)) == pytest.approx(cfg.clip_norm, rel=1e-6)


def test_config_round_trip_and_errors():
  c = optim.default_config()
  assert optim.from_config(c) == optim.OptimConfig()
  c.groups.metric.stage = "stage3"
  with pytest.raises(ValueError, match="stage3"):
    optim.from_config(c)
  c = optim.default_config()
  c.param_groups = ((r"^ground/", "freeze"),)
  with pytest.raises(ValueError, match="freeze"):
    optim.from_config(c)
  c = optim.default_config()
  c.stages = (("stage1", 0.5), ("stage2", 0.2))
  with pytest.raises(ValueError, match="sum to 1"):
    optim.from_config(c)


def test_weight_decay_reaches_kernels_only():
  """A zero gradient leaves only AdamW's decoupled decay: kernels shrink; tokens, position
  embeddings (also 2+-D), LayerScale gammas and biases keep their values."""
  cfg = optim.OptimConfig()
  params = {"satellite": {"encoder": {"pos_embed": jnp.ones((1, 5, 4)),
                                      "register_tokens": jnp.ones((1, 2, 4)),
                                      "proj": {"kernel": jnp.ones((4, 4)), "bias": jnp.ones(4)},
                                      "ls": {"gamma": jnp.ones(4)}}}}
  labels = optim.group_labels(cfg, params)
  trainable, _ = optim.split(params, labels, [g for g, _ in cfg.groups])
  tx = optim.make_optimizer(cfg, labels, 10)
  updates, _ = tx.update(jax.tree.map(jnp.zeros_like, trainable), tx.init(trainable), trainable)
  moved = {k: float(jnp.abs(v).max()) for k, v in optim.flat(updates).items()}
  assert moved.pop("satellite/encoder/proj/kernel") > 0
  assert moved == dict.fromkeys(moved, 0.0) and len(moved) == 4
