"""Training: `train_and_evaluate(config, workdir)`, what `python train.py` runs.

    sources -> pipeline -> global batches (every host its shard) -> train_step -> checkpoints, logs

Two tasks share this loop:
  "metric"  the satellite-guided metric model (paper): the ground Pi3 frozen, stage 1 trains the
            satellite clone, fusion, beta and C heads and the alignment FPN, stage 2 the correction
            (D_dX and the part of the fusion only it reads)
  "base"    the Pi3 base alone, with Pi3's own scale-invariant loss and its confidence term (the
            embedded synthetic world has no pretrained Pi3, so its demo trains one first: stage 0)
Which parameters train when is data (`config.optim`, see satjax.optim).

The train step is pure: `train_step(state, frozen, batch) -> (state, metrics)`, jitted with explicit
shardings over a (data, fsdp) mesh, the state donated, the frozen params an undonated argument. One
executable per stage (the stage's live groups are static: idle groups are not differentiated), all
compiled before the first step, and kept for another run of the same setup in the process. A
non-finite loss or gradient is recorded in the state (its step and terms); the loop stops at the
next log, checkpoint or evaluation, before anything of the state is written or evaluated, so the
last checkpoint is the run's last good state. (The step does not keep the old state beside the
new one to fall back on: that held new parameters and moments as temporaries, twice the trainable
bytes, bench/RESULTS.md.)
"""

import dataclasses
import functools
import importlib.util
import json
import logging
import math
import os
import time
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from satjax import (checkpoint, evaluate, geometry, hosts, losses, objective, optim, sharding,
                    static_config, viz, writer)
from satjax.data import pipeline, sources as data_sources
from satjax.models import convert, precision, satmetric
from satjax.models.pi3 import Pi3

TASKS = ("metric", "base")


@flax.struct.dataclass
class TrainState:
  step: jax.Array        # () int32: the next step to run
  params: Any            # the trainable parameters (every group but "frozen")
  opt_state: Any
  rng: jax.Array         # () uint32 key data; each step uses fold_in(rng, step)
  bad_step: jax.Array    # () int32: first step whose loss or gradient was not finite, -1 if none
  bad_terms: jax.Array   # (T,) bool: which loss terms were not finite at bad_step


# --------------------------------------------------------------------------------------------------
# Tasks: the loss and the initial parameters


@dataclasses.dataclass(frozen=True)
class Task:
  """What is trained: its loss over the full params and the names of the terms it returns."""
  kind: str
  model: satmetric.SatMetricConfig
  objective: objective.ObjectiveConfig
  terms: tuple[str, ...]

  def loss(self, params: Any, batch: dict[str, jax.Array], rng: jax.Array):
    del rng  # no stochastic layers yet; the step still derives one per step
    if self.kind == "metric":
      pred = objective.predict(self.model, self.objective, params, batch)
      return objective.loss(self.model, self.objective, pred, objective.targets(batch))
    return base_loss(self.model.pi3, params, batch)


def base_loss(pi3_config, params: Any, batch: dict[str, jax.Array]):
  """Pi3's own training loss on the ground Pi3 (`params["ground"]`), terms as (value, 1) pairs."""
  tgt = objective.targets(batch)
  out = Pi3(pi3_config).apply({"params": params["ground"]}, batch["images"], tgt["view_mask"][:, :])
  world = geometry.transform_points(tgt["gt_poses"], tgt["gt_local_points"])
  # The synthetic world's depth is exact wherever there is a surface: every sample gets the normal
  # term, and a pixel without depth sees the sky (Pi3's confidence term pushes it to 0 there).
  normal = jnp.ones(world.shape[0], bool)
  total, d = losses.pi3_loss(out["local_points"], out["camera_poses"], world, tgt["point_mask"],
                             tgt["gt_poses"], normal, view_mask=tgt["view_mask"],
                             conf=out["conf"], sky=~tgt["point_mask"])
  one = jnp.ones((), jnp.float32)
  return total, {k: (d[k] * one, one) for k in BASE_TERMS}


BASE_TERMS = ("local_pts_loss", "normal_loss", "trans_loss", "rot_loss", "conf_loss",
              "conf_positive")


def make_task(config: ml_collections.ConfigDict) -> Task:
  if config.task not in TASKS:
    raise ValueError(f"config.task must be one of {TASKS}, got {config.task!r}")
  model = static_config.to_dataclass(satmetric.SatMetricConfig, config.model, "config.model")
  obj = static_config.to_dataclass(objective.ObjectiveConfig, config.objective, "config.objective")
  if not math.isclose(obj.meters_per_pixel, config.data.meters_per_pixel):
    raise ValueError(f"config.objective.meters_per_pixel ({obj.meters_per_pixel}) must equal "
                     f"config.data.meters_per_pixel ({config.data.meters_per_pixel}): the BEV grid "
                     "is the satellite patch's")
  unknown = [p for p in config.eval.protocols if p not in evaluate.PROTOCOLS]
  if unknown:  # found now, not after training
    raise ValueError(f"config.eval.protocols: unknown {unknown}; known: "
                     f"{sorted(evaluate.PROTOCOLS)}")
  if config.task == "base":
    terms = BASE_TERMS
  else:
    terms = objective.TERMS[:3] + (("triplet",) if model.use_satellite else ()) + ("points",)
    terms += objective.BASELINE_TERMS if model.ground_only_baseline else ()
  return Task(config.task, model, obj, terms)


# One function object per task (and per setup below): JAX keeps traces by the function traced, so
# a second run of the same setup in this process (a resume, a sweep, the tests) traces its
# initialisers no more than `_COMPILED_STEPS` its steps.
@functools.cache
def _pi3_init(task: Task):
  p = task.model.pi3.encoder.patch_size
  return lambda r: Pi3(task.model.pi3).init(r, jnp.zeros((1, 1, p, p, 3)))["params"]


@functools.cache
def _build_params(task: Task):
  """(rng, pi3 params) -> the full params of the task."""
  if task.kind == "base":
    return lambda r, pi3: {"ground": pi3}
  return lambda r, pi3: satmetric.init_params(r, task.model, pi3)


@dataclasses.dataclass(frozen=True)
class Setup:
  """Everything about a run that follows from its config, before any array exists."""
  task: Task
  optim: optim.OptimConfig
  total_steps: int
  mesh: jax.sharding.Mesh
  labels: dict[str, str]                 # param path -> group
  tx: optax.GradientTransformation       # inits the state; each stage's step builds its own
  param_shapes: Any                      # ShapeDtypeStructs (with shardings) of all params
  state_shapes: TrainState               # ShapeDtypeStructs (with shardings), trainable part
  frozen_shapes: Any                     # in the dtypes the loss reads them in (_frozen_as_read)

  @property
  def trainable_groups(self) -> tuple[str, ...]:
    return tuple(g for g, _ in self.optim.groups)

  def program_key(self) -> tuple:
    """Everything the setup's programs depend on, hashable: equal setups, equal programs."""
    trees = (self.param_shapes, self.state_shapes, self.frozen_shapes)
    return (self.task, self.optim, self.total_steps, self.mesh, tuple(sorted(self.labels.items())),
            *((jax.tree.structure(t), tuple(jax.tree.leaves(t))) for t in trees))


def make_setup(config: ml_collections.ConfigDict, total_steps: int,
               mesh: jax.sharding.Mesh | None = None) -> Setup:
  task = make_task(config)
  optim_config = optim.from_config(config.optim)
  mesh = sharding.make_mesh(tuple(config.mesh_shape)) if mesh is None else mesh
  rules = tuple(tuple(r) for r in config.sharding_rules)
  rng = jax.random.key(config.seed)
  shapes = jax.eval_shape(_build_params(task), rng, jax.eval_shape(_pi3_init(task), rng))
  shardings = sharding.param_shardings(mesh, shapes, rules)
  with_sh = lambda t, sh: jax.tree.map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), t, sh)
  param_shapes = with_sh(shapes, shardings)
  labels = optim.group_labels(optim_config, shapes)
  trainable, frozen = optim.split(param_shapes, labels, [g for g, _ in optim_config.groups])
  frozen = _frozen_as_read(task, trainable, frozen, config.data)
  tx = optim.make_optimizer(optim_config, labels, total_steps)
  opt_shapes = jax.eval_shape(tx.init, trainable)
  opt_sh = sharding.opt_state_shardings(mesh, tx, opt_shapes, optim.split(
      shardings, labels, [g for g, _ in optim_config.groups])[0])
  rep = sharding.replicated(mesh)
  scalar = lambda dtype, shape=(): jax.ShapeDtypeStruct(shape, dtype, sharding=rep)
  state_shapes = TrainState(
      step=scalar(jnp.int32), params=trainable, opt_state=with_sh(opt_shapes, opt_sh),
      rng=scalar(jnp.uint32, jax.random.key_data(rng).shape), bad_step=scalar(jnp.int32),
      bad_terms=scalar(jnp.bool_, (len(task.terms),)))
  return Setup(task, optim_config, total_steps, mesh, labels, tx, param_shapes, state_shapes,
               frozen)


def _frozen_as_read(task: Task, trainable: Any, frozen: Any, data_config) -> Any:
  """The frozen params' shapes with each leaf that the loss only reads in a narrower dtype held in
  it (`precision.held_dtypes`): a bfloat16 model's frozen Pi3 lives in bfloat16, half the memory,
  and the step no longer casts it on every call, to the same bits. A float32 model is not traced."""
  if not jax.tree.leaves(frozen) or jnp.dtype(task.model.pi3.compute_dtype) == jnp.float32:
    return frozen
  loss = lambda f, t, b: task.loss(optim.merge(t, f), b, None)
  return _held_shapes(loss, frozen, trainable, pipeline.batch_shapes(data_config))


def _held_shapes(fn, shapes: Any, *args) -> Any:
  """`shapes` (ShapeDtypeStructs with shardings) in the dtypes `fn(shapes, *args)` holds them in
  (`precision.held_dtypes`)."""
  return jax.tree.map(lambda s, d: jax.ShapeDtypeStruct(s.shape, d, sharding=s.sharding),
                      shapes, precision.held_dtypes(fn, shapes, *args))


def _shardings(shapes: Any) -> Any:
  return jax.tree.map(lambda s: s.sharding, shapes)


def _kept(cache: dict, keep: int, key: tuple, make) -> Any:
  """cache[key], made by make() the first time it is asked for; beyond `keep` keys the oldest
  goes."""
  if key not in cache:
    if len(cache) >= keep:
      del cache[next(iter(cache))]
    cache[key] = make()
  return cache[key]


# The jitted initialisers of the last few setups, by Setup.program_key (see `_pi3_init`).
_INITIALISERS: dict[tuple, Any] = {}
_KEEP_INITIALISERS = 16  # the four kinds (base, params, frozen params, moments) of four setups


def _once(key: tuple, make) -> Any:
  return _kept(_INITIALISERS, _KEEP_INITIALISERS, key, make)


def load_base(setup: Setup, config: ml_collections.ConfigDict) -> Any:
  """The base Pi3's params, placed with the mesh's shardings: config.init.pi3_checkpoint's, or
  drawn from config.seed without one."""
  base = config.init.pi3_checkpoint
  if base:
    return convert.load_base(base, setup.task.model.pi3, setup.param_shapes["ground"])
  draw = _once((setup.program_key(), "base"), lambda: jax.jit(
      _pi3_init(setup.task), out_shardings=_shardings(setup.param_shapes["ground"])))
  return draw(jax.random.key(config.seed))


def init_params(setup: Setup, config: ml_collections.ConfigDict, trainable: bool = True,
                pi3: Any = None) -> tuple[Any, Any]:
  """(trainable, frozen) initial parameters, created already sharded from the base `pi3`
  (default: `load_base`, consumed) and the config's seed; the frozen ones in the dtypes of
  `setup.frozen_shapes`. trainable=False: (None, frozen), the trainable ones never built (a
  resume or an evaluation restores them)."""
  task = setup.task
  rng = jax.random.key(config.seed)
  pi3 = load_base(setup, config) if pi3 is None else pi3

  def build(r, pi3):
    live, frozen = optim.split(_build_params(task)(r, pi3), setup.labels, setup.trainable_groups)
    frozen = jax.tree.map(lambda a, s: a.astype(s.dtype), frozen, setup.frozen_shapes)
    return (live if trainable else None), frozen

  live_sh = _shardings(setup.state_shapes.params) if trainable else None
  # The base is donated: on an accelerator its buffers become the params built from it (a float32
  # frozen Pi3 is them), not a second copy of Pi3 held while they are made. On the CPU a base read
  # from safetensors is host pages the arrays adopted without a copy, which XLA cannot write
  # into: there the build copies it once (the input is still freed after).
  return _once((setup.program_key(), "params", trainable), lambda: jax.jit(
      build, out_shardings=(live_sh, _shardings(setup.frozen_shapes)), donate_argnums=1))(rng, pi3)


def init_state(setup: Setup, config: ml_collections.ConfigDict, pi3: Any = None
               ) -> tuple[TrainState, Any]:
  """(the initial train state, the frozen params), created already sharded (from `pi3` as
  init_params)."""
  task = setup.task
  rng = jax.random.key(config.seed)
  trainable, frozen = init_params(setup, config, pi3=pi3)
  opt_state = _once((setup.program_key(), "opt_state"), lambda: jax.jit(
      setup.tx.init, out_shardings=_shardings(setup.state_shapes.opt_state)))(trainable)
  state = TrainState(step=jnp.zeros((), jnp.int32), params=trainable, opt_state=opt_state,
                     rng=jax.random.key_data(rng), bad_step=jnp.full((), -1, jnp.int32),
                     bad_terms=jnp.zeros((len(task.terms),), bool))
  return jax.device_put(state, _shardings(setup.state_shapes)), frozen


def jit_train_step(setup: Setup, stage: str, batch_shapes: dict[str, Any]):
  """The jitted train step of `stage` (its groups live), shardings explicit, the state donated."""
  sharding.check_batch("data.batch_size", jax.tree.leaves(batch_shapes)[0].shape[0], setup.mesh)
  tx = optim.make_optimizer(setup.optim, setup.labels, setup.total_steps, stage)
  fn = functools.partial(train_step, task=setup.task, tx=tx, labels=setup.labels,
                         live=optim.live_groups(setup.optim, stage), optim_config=setup.optim,
                         total_steps=setup.total_steps)
  return jax.jit(fn, in_shardings=(_shardings(setup.state_shapes), _shardings(setup.frozen_shapes),
                                   _shardings(batch_shapes)),
                 out_shardings=(_shardings(setup.state_shapes), sharding.replicated(setup.mesh)),
                 donate_argnums=(0,))


# The last few compiled steps of this process, by everything their program depends on: a second
# run of the same setup here (a resume in a notebook, a rerun, the tests) traces and compiles none.
_COMPILED_STEPS: dict[tuple, Any] = {}
_KEEP_COMPILED = 4  # two runs of two stages


def compiled_train_step(setup: Setup, stage: str, batch_shapes: dict[str, Any]):
  """`jit_train_step` lowered on the setup's shapes and compiled, or the one compiled before."""
  trees = (setup.state_shapes, setup.frozen_shapes, batch_shapes)
  key = (setup.program_key(), stage, jax.tree.structure(batch_shapes),
         tuple(jax.tree.leaves(batch_shapes)))
  return _kept(_COMPILED_STEPS, _KEEP_COMPILED, key,
               lambda: jit_train_step(setup, stage, batch_shapes).lower(*trees).compile())


def first_batch(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh
                ) -> tuple[dict[str, jax.Array], dict[str, Any]]:
  """(the first global batch of the config's training data, stats dropped; its
  ShapeDtypeStructs with shardings): what a train step is lowered on and run with outside the
  loop (benchmarks, tests)."""
  train, weights = data_sources.train_sources(config)
  host = next(iter(pipeline.build_dataset(train, config.data, weights=weights)))
  batch = pipeline.make_global_batch(host, sharding.batch_sharding(mesh))
  batch.pop(pipeline.STATS_KEY)
  return batch, _abstract(batch)


def _abstract(arrays: Any) -> Any:
  return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding), arrays)


def lower_train_step(config: ml_collections.ConfigDict, stage: str | None = None,
                     mesh: jax.sharding.Mesh | None = None, total_steps: int = 1000):
  """The train step of `stage` (default: the first) lowered on abstract arrays: no parameter or
  batch is allocated, so any preset can be inspected on any machine (`.cost_analysis()`, or
  `.compile().memory_analysis()` for the per-device memory)."""
  setup = make_setup(config, total_steps, mesh)
  batch = pipeline.batch_shapes(config.data, sharding.batch_sharding(setup.mesh))
  stage = stage or setup.optim.stages[0][0]
  return jit_train_step(setup, stage, batch).lower(setup.state_shapes, setup.frozen_shapes, batch)


# --------------------------------------------------------------------------------------------------
# The train step


def train_step(state: TrainState, frozen: Any, batch: dict[str, jax.Array], *, task: Task,
               tx: optax.GradientTransformation, labels: dict[str, str], live: tuple[str, ...],
               optim_config: optim.OptimConfig, total_steps: int):
  """One update of the live groups; everything else in `state` passes through."""
  live_params, idle_params = optim.split(state.params, labels, live)
  rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

  def loss_fn(lp):
    return task.loss(optim.merge(lp, idle_params, frozen), batch, rng)

  (total, terms), live_grads = jax.value_and_grad(loss_fn, has_aux=True)(live_params)
  grads = optim.merge(live_grads, jax.tree.map(jnp.zeros_like, idle_params))
  grad_norm = optax.tree.norm(grads)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)

  term_ok = jnp.stack([jnp.isfinite(terms[k][0]) for k in task.terms])
  ok = jnp.isfinite(total) & jnp.isfinite(grad_norm) & term_ok.all()
  first_bad = (state.bad_step < 0) & ~ok
  state = state.replace(
      step=state.step + 1, params=params, opt_state=opt_state,
      bad_step=jnp.where(first_bad, state.step, state.bad_step),
      bad_terms=jnp.where(first_bad, ~term_ok, state.bad_terms))
  metrics = {"loss": total, "grad_norm": grad_norm,
             **{k: s / jnp.maximum(c, 1.0) for k, (s, c) in terms.items()},
             **{f"lr/{g}": lr for g, lr in
                optim.learning_rates(optim_config, total_steps, state.step - 1).items()}}
  return state, metrics


# --------------------------------------------------------------------------------------------------
# The loop


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> None:
  """jax.distributed.initialize, with CPU collectives over gloo (so CPU hosts can train together).

  Without arguments JAX finds the cluster itself (SLURM, TPU pods, ...)."""
  if jax.config.jax_platforms in (None, "", "cpu"):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                             process_id=process_id)


def _log_row(metrics: dict, stage: str, rate: float, eta_s: float) -> dict:
  return {"stage": stage, **{k: float(v) for k, v in metrics.items()}, "steps_per_s": rate,
          "eta_s": eta_s}


def _progress(step: int, total: int, row: dict, terms: tuple[str, ...]) -> str:
  eta = row["eta_s"]
  eta_s = f"{int(eta // 3600)}:{int(eta % 3600 // 60):02d}:{int(eta % 60):02d}" if math.isfinite(
      eta) else "?"
  parts = " ".join(f"{k}={row[k]:.4g}" for k in terms if k in row)
  return (f"step {step}/{total} [{row['stage']}] {row['steps_per_s']:.2f} steps/s ETA {eta_s} "
          f"loss={row['loss']:.4g} {parts} |g|={row['grad_norm']:.3g}")


class _QuietLibraries(logging.Filter):
  """Keeps the INFO chatter of Orbax, grain and JAX out of the training log (warnings pass, but
  Orbax's notice that an evaluation opens the checkpoints read-only)."""

  folders = tuple(os.path.join(folder, "") for lib in ("orbax", "grain", "jax")
                  for folder in importlib.util.find_spec(lib).submodule_search_locations)
  notices = ("Given directory is read only",)

  def filter(self, record: logging.LogRecord) -> bool:
    if not record.pathname.startswith(self.folders):
      return True
    return record.levelno >= logging.WARNING and not str(record.msg).startswith(self.notices)


def use_compilation_cache() -> None:
  """Turns on JAX's persistent compilation cache (default ~/.cache/satjax/jax, or
  $JAX_COMPILATION_CACHE_DIR), so a second run of the same program compiles nothing it compiled
  before. train.py and eval.py call it first thing."""
  path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
      os.path.expanduser("~"), ".cache", "satjax", "jax")
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def quiet_library_logs() -> None:
  for handler in logging.getLogger().handlers + logging.getLogger("absl").handlers:
    if not any(isinstance(f, _QuietLibraries) for f in handler.filters):
      handler.addFilter(_QuietLibraries())


def resolve_total_steps(config: ml_collections.ConfigDict, train: dict | None = None) -> int:
  """config.total_steps, or for -1 one pass over the training sources (their noise epochs
  included)."""
  if int(config.total_steps) > 0:
    return int(config.total_steps)
  if int(config.total_steps) == 0:
    raise ValueError("config.total_steps = 0: nothing to train (-1 trains one pass over the data)")
  if int(config.data.batch_size) < 1:  # one pass is samples // batch_size steps
    raise ValueError(f"config.data.batch_size must be >= 1 samples, got {config.data.batch_size}")
  train = data_sources.train_sources(config)[0] if train is None else train
  samples = sum(len(s) for s in train.values())
  if samples < config.data.batch_size:
    raise ValueError(f"config.total_steps = -1 (one pass) is no step: the training sources hold "
                     f"{samples} samples, fewer than config.data.batch_size = "
                     f"{config.data.batch_size}")
  return samples // config.data.batch_size


def trained_until(setup: Setup) -> int:
  """The step at which training ends: total_steps, or the end of the last stage whose groups hold
  parameters when the stages after it train none (stage 2 of the nocorrection ablation, whose
  model has no correction: its steps would only run forwards). An empty stage before a stage that
  trains is refused."""
  held = set(setup.labels.values())
  bounds = optim.stage_bounds(setup.optim, setup.total_steps)
  stages = [s for s, (first, end) in bounds.items() if end > first]  # those with steps
  trains = {s: bool(held & set(optim.live_groups(setup.optim, s))) for s in stages}
  live = [s for s in stages if trains[s]]
  starved = [s for s, fraction in setup.optim.stages if fraction > 0 and s not in stages]
  if starved:  # a smoke test's few steps, rounded: said, not refused
    logging.warning("stage(s) %s of config.optim.stages get no step of total_steps = %d",
                    starved, setup.total_steps)
  if not live:
    raise ValueError("no stage of config.optim.stages with steps trains a parameter (every "
                     f"group of {stages} is empty)")
  empty = [s for s in stages[:stages.index(live[-1])] if not trains[s]]
  if empty:
    raise ValueError(f"stage(s) {empty} of config.optim.stages train no parameter (their groups "
                     f"{[optim.live_groups(setup.optim, s) for s in empty]} match none) but come "
                     "before a stage that does: give them a parameter or a fraction of 0")
  return bounds[live[-1]][1]


def check_run_config(config: ml_collections.ConfigDict, setup: Setup) -> None:
  """What would otherwise fail only in the compile or after training: the step intervals are
  positive, the images' sides multiples of Pi3's patch, the batch split over the devices, and
  what the evaluation at the end would refuse (evaluate.check_config)."""
  patch, size = setup.task.model.pi3.encoder.patch_size, tuple(config.data.image_size)
  if any(int(n) % patch for n in size):  # (the satellite's: SatMetricConfig checks it)
    raise ValueError(f"config.data.image_size = {size}: Pi3 needs multiples of its patch, "
                     f"{patch} px")
  intervals = {"log_every_steps": config.log_every_steps,
               "checkpoint.every_steps": config.checkpoint.every_steps}
  for field, value in intervals.items():
    if int(value) < 1:
      raise ValueError(f"config.{field} must be >= 1, got {value}")
  if int(config.eval_every_steps or 0) < 0:
    raise ValueError(f"config.eval_every_steps must be >= 0 (0: only at the end), got "
                     f"{config.eval_every_steps}")
  sharding.check_batch("data.batch_size", config.data.batch_size, setup.mesh)
  if config.task == "metric" and config.eval.protocols:
    evaluate.check_config(config, tuple(config.eval.protocols), setup.mesh)


def preflight(config: ml_collections.ConfigDict, train: dict | None = None) -> tuple[Setup, int]:
  """Every check a run makes of its config before it writes or compiles anything (the model's
  shapes traced, the data's index read, no weight loaded); a ValueError names the field. Returns
  the setup and the step training ends at (`trained_until`). `train`: the training sources, if
  open already."""
  setup = make_setup(config, resolve_total_steps(config, train))
  last_step = trained_until(setup)
  check_run_config(config, setup)
  return setup, last_step


def final_step(config: ml_collections.ConfigDict) -> int:
  """The step of a finished run's last checkpoint and evaluation (`trained_until`)."""
  return trained_until(make_setup(config, resolve_total_steps(config)))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str,
                       stop_after: int | None = None) -> dict[str, Any]:
  """Trains `config` in `workdir`, resuming from its latest checkpoint; returns the last metrics.

  stop_after: end this run at that step (with a checkpoint), as a preempted job would; the next
  call resumes there. The schedule is always the one of the full `total_steps`.
  """
  quiet_library_logs()
  t_start = time.perf_counter()
  workdir = os.path.abspath(workdir)
  data_sources.check_paths(config)  # missing data or checkpoints stop here, before compiling
  try:  # what only reads the config, opens the data and shapes the model: nothing written yet
    train, weights = data_sources.train_sources(config)
    setup, last_step = preflight(config, train)
    total_steps = setup.total_steps
    data_it = iter(pipeline.build_dataset(train, config.data, weights=weights))
    pi3 = load_base(setup, config)  # before the checkpoint folder: a bad base leaves none behind
  except (ValueError, FileNotFoundError) as e:  # a folder that is no converted Pi3 is the latter
    raise ConfigError(str(e)) from e
  task = setup.task
  logging.info("parameter groups:\n%s", optim.describe(setup.param_shapes, setup.labels))
  bounds = optim.stage_bounds(setup.optim, total_steps)
  ckpt = _open_checkpoints(workdir, config, bounds)
  # From here on, whatever stops the run (a mismatched config, a compile error, Ctrl-C, data
  # that runs out) closes the checkpoints, a save in flight completed: the next run resumes from
  # it, and a rerun in this process opens them after this one's background work has ended. The
  # data's threads and worker processes end with it, too.
  log = None
  try:
    meta = {**_run_meta(config, pi3), "task": task.kind, "total_steps": total_steps,
            "processes": jax.process_count()}
    state, frozen, start, skipped_before = _resume_or_init(setup, config, pi3, ckpt, data_it,
                                                           meta)
    # (A run of an older version may have trained on past last_step: it is finished where it is.)
    end = max(start, last_step if stop_after is None else min(last_step, int(stop_after)))
    final = end >= last_step
    again = start == end and final  # a finished run run again: its final evaluation runs again
    log = _open_logs(config, workdir, start, again)
    batches = _TrainBatches(data_it, config, train, last_step, setup.mesh)
    evaluates = task.kind == "metric" and bool(config.eval.protocols)
    # Every eval_every_steps, but the last step's, which the final evaluation is.
    eval_due = lambda step: bool(evaluates and config.eval_every_steps
                                 and step % config.eval_every_steps == 0 and step != last_step)
    if start and eval_due(start) and _eval_missing(workdir, start):  # it died evaluating `start`
      _evaluate(config, workdir, optim.merge(state.params, frozen), start, setup.mesh, log)
    batch = batches.next(start) if start < end else None
    steps = _compile_stages(setup, bounds, start, end, batch)
    # The hosts start stepping together, whoever compiled slower.
    checkpoint.wait_for_every_process()

    skipped, t_log, step_log, metrics = 0, time.perf_counter(), start, None
    for step in range(start, end):
      stage = optim.stage_at(setup.optim, total_steps, step)
      stats = batch.pop(pipeline.STATS_KEY)
      state, metrics = steps[stage](state, frozen, batch)
      skipped += int(stats["num_skipped"])
      done = step + 1
      finish = done == end
      log_now = done % config.log_every_steps == 0 or finish
      save_now = (done % config.checkpoint.every_steps == 0 or finish
                  or done in [e for _, e in bounds.values()])
      eval_now = eval_due(done)
      if log_now or save_now or eval_now:
        _check_finite(state, task, ckpt)
      if log_now or save_now:
        skipped_total = skipped_before + data_sources.sum_over_hosts(skipped)
      if log_now:
        now = time.perf_counter()
        rate = (done - step_log) / max(now - t_log, 1e-9)
        row = _log_row(jax.device_get(metrics), stage, rate, (last_step - done) / rate)
        row["num_skipped"] = skipped_total
        _write_row(log, done, row)
        logging.info(_progress(done, last_step, row, task.terms))
        t_log, step_log = now, done
      if save_now:
        ckpt.save(done, state.params, state.opt_state, _train_item(state), data_it,
                  {**meta, "step": done, "stage": stage, "num_skipped": skipped_total})
      if not finish:
        batch = batches.next(done)
      if eval_now:
        t_eval = time.perf_counter()
        _evaluate(config, workdir, optim.merge(state.params, frozen), done, setup.mesh, log)
        t_log += time.perf_counter() - t_eval  # the steps' rate leaves the evaluation out
  except BaseException:
    if log is not None:  # its events flushed, its writer's thread ended
      log.close()
    raise
  finally:
    ckpt.wait()
    ckpt.close()
    data_it.close()
  try:
    results = _finish(config, workdir, setup, optim.merge(state.params, frozen), log,
                      end if final else None, t_start)
  finally:
    log.close()
  out = {} if metrics is None else {k: float(v) for k, v in jax.device_get(metrics).items()}
  return {"train": out, "eval": results}


def _open_checkpoints(workdir: str, config: ml_collections.ConfigDict,
                      bounds: dict[str, tuple[int, int]]) -> checkpoint.Checkpointer:
  """The run's checkpoints, every stage's last step but the run's kept; the run's first write,
  so a workdir below a file or on a read-only disk is said in one line (ConfigError)."""
  folder = os.path.join(workdir, "checkpoints")
  try:
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK | os.X_OK):
      raise PermissionError(13, "not writable", folder)
  except OSError as e:
    raise ConfigError(f"workdir {workdir}: cannot write {e.filename}: {e.strerror}") from None
  return checkpoint.Checkpointer(folder, config.checkpoint.keep,
                                 keep_steps=[end for _, end in bounds.values()][:-1])


def _resume_or_init(setup: Setup, config: ml_collections.ConfigDict, pi3: Any,
                    ckpt: checkpoint.Checkpointer, data_it, meta: dict[str, Any]
                    ) -> tuple[TrainState, Any, int, int]:
  """(state, frozen params, step, samples skipped before it over all hosts): from the latest
  checkpoint, the data iterator set to its position, or a fresh state at step 0."""
  start = ckpt.latest_step()
  if start is None:
    state, frozen = init_state(setup, config, pi3)
    return state, frozen, 0, 0
  # Only the frozen params are built: the trainable state is read into its shapes.
  shapes = setup.state_shapes
  _check_resumable(ckpt.meta(start), meta, ckpt.directory, start)
  params, opt_state, train_item, saved = ckpt.restore(start, shapes.params, shapes.opt_state,
                                                      _train_item(shapes), data_it)
  _, frozen = init_params(setup, config, trainable=False, pi3=pi3)
  logging.info("resumed from step %d", start)
  return (TrainState(params=params, opt_state=opt_state, **train_item), frozen, int(start),
          int(saved.get("num_skipped", 0)))


def _open_logs(config: ml_collections.ConfigDict, workdir: str, start: int,
               again: bool) -> writer.MetricWriter:
  """The run's writer, config.json written and the logs cut to what the steps up to `start`
  wrote (a run that died wrote more), less the evaluation that runs `again` (a finished run's
  final one). Process 0 writes, and every host hears whether that failed: the others went on to
  wait in the next barrier for a host that had left, until JAX aborted them all (minutes later,
  a fatal error of its shutdown barrier on every host)."""
  # TensorBoard shows what the logs hold: an earlier run's event files are hidden from step 1 on
  # and the rows kept are written again. (Those files may lack rows the logs have: a killed
  # process loses the events its writer had not flushed yet, up to two minutes of them.)
  tensorboard = os.path.join(workdir, "tensorboard")
  earlier = bool(start) or (os.path.isdir(tensorboard) and bool(os.listdir(tensorboard)))

  def open_logs() -> writer.MetricWriter:
    log = writer.MetricWriter(workdir, purge_step=1 if earlier else None)
    try:
      log.write_config(config)
      _truncate_log(os.path.join(workdir, "metrics.jsonl"), start)
      _truncate_log(os.path.join(workdir, "eval_metrics.jsonl"), start - again)
      for name in ("metrics.jsonl", "eval_metrics.jsonl") if earlier and log.active else ():
        path = os.path.join(workdir, name)
        for row in writer.read_metrics(path) if os.path.exists(path) else ():
          log.tensorboard(row, name)
    except BaseException:
      log.close()
      raise
    return log

  return hosts.together(open_logs, lambda failed: (
      f"writing the logs in {workdir} failed on host(s) {failed} (their log says why)"))


class _TrainBatches:
  """This host's batches as global arrays over the mesh, a batch of padding only skipped."""

  def __init__(self, data_it, config: ml_collections.ConfigDict, train: dict, last_step: int,
               mesh: jax.sharding.Mesh):
    self._it, self._config, self._last_step = data_it, config, last_step
    self._num_samples = sum(len(s) for s in train.values())
    self._sharding = sharding.batch_sharding(mesh)
    # Finite data: each host's shard ends on its own (shards differ by a record, and by the bad
    # samples skipped), so the hosts agree on every step that all of them have a batch.
    self._finite = config.data.num_epochs is not None and config.data.num_epochs >= 0

  def next(self, step: int) -> dict:
    """The batch of `step`; DataExhaustedError where a finite stream ran out on any host."""
    host, skipped = next(self._it, None), 0
    while host is not None and not host["sample_mask"].any():
      # Padding only: the stream's last samples were bad. It trains nothing, and a resumed
      # iterator ends there instead, so neither run takes that step.
      skipped += int(host[pipeline.STATS_KEY]["num_skipped"])
      host = next(self._it, None)
    if self._finite and data_sources.sum_over_hosts(host is None):  # one host: no collective
      host = None
    if host is None:
      raise DataExhaustedError(
          f"the training data ran out before step {step + 1} of {self._last_step}: "
          f"config.data.num_epochs = {self._config.data.num_epochs} passes over the "
          f"{self._num_samples} training samples; raise it (-1 repeats forever) or lower "
          "config.total_steps. Every checkpoint saved is complete.")
    host[pipeline.STATS_KEY]["num_skipped"] += skipped
    return pipeline.make_global_batch(host, self._sharding)


def _compile_stages(setup: Setup, bounds: dict[str, tuple[int, int]], start: int, end: int,
                    batch: dict | None) -> dict[str, Any]:
  """The compiled train step of every stage with a step in [start, end), before the first."""
  to_run = [stage for stage, (first, stage_end) in bounds.items()
            if start < end and stage_end > max(first, start) and first < end]
  if not to_run:
    return {}
  logging.info("compiling the train step of %s", ", ".join(to_run))
  t_compile = time.perf_counter()
  shapes = _abstract({k: v for k, v in batch.items() if k != pipeline.STATS_KEY})
  steps = {stage: compiled_train_step(setup, stage, shapes) for stage in to_run}
  logging.info("compiled in %.0f s", time.perf_counter() - t_compile)
  return steps


def _finish(config: ml_collections.ConfigDict, workdir: str, setup: Setup, params: Any,
            log: writer.MetricWriter, final_step: int | None, t_start: float) -> dict:
  """After the last step: the curves, and at the run's final step (None: not reached) a base's
  export and the final evaluation, its tables printed; returns the evaluation's results."""
  def draw_curves():
    if os.path.exists(os.path.join(workdir, "metrics.jsonl")):
      viz.plot_curves(os.path.join(workdir, "metrics.jsonl"), os.path.join(workdir, "curves.png"))

  # On process 0, every host hearing whether it failed: the export and the evaluation that
  # follow wait for every host.
  hosts.on_host_0(f"drawing the curves in {workdir}", draw_curves)
  if final_step is None:
    return {}
  task = setup.task
  if task.kind == "base":
    export_base(os.path.join(workdir, "pi3"), task, params)
  if task.kind != "metric" or not config.eval.protocols:
    return {}
  results = _evaluate(config, workdir, params, final_step, setup.mesh, log)
  for name in config.eval.protocols:
    print(evaluate.markdown_table(name, results[name]))
  if config.eval.result_line:
    print(evaluate.result_line(results, time.perf_counter() - t_start))
  return results


def _eval_missing(workdir: str, step: int) -> bool:
  """Whether DIR/eval_metrics.jsonl lacks `step`'s row; process 0 reads it, every process agrees."""
  path = os.path.join(workdir, "eval_metrics.jsonl")
  missing = jax.process_index() == 0 and not any(
      r["step"] == step for r in (writer.read_metrics(path) if os.path.exists(path) else ()))
  return data_sources.sum_over_hosts(int(missing)) > 0


def _evaluate(config, workdir, params, step, mesh, log) -> dict:
  results = evaluate.evaluate(config, params, workdir, step=step, mesh=mesh)
  flat = {f"{p}/{src}/{row}/{k}": v for p, by_src in results.items() for src, rows in by_src.items()
          for row, vals in rows.items() for k, v in vals.items()}
  _write_row(log, step, flat, "eval_metrics.jsonl")
  return results


def _write_row(log: writer.MetricWriter, step: int, row: dict,
               filename: str = "metrics.jsonl") -> None:
  """log.write, by process 0, every host hearing whether it failed (a full disk): the others
  would go on into the next step's collectives and wait there for a host that had left."""
  hosts.together(lambda: log.write(step, row, filename), lambda failed: (
      f"writing {os.path.join(log.workdir, filename)} failed on host(s) {failed} (their log says "
      "why)"))


def restore_for_eval(config: ml_collections.ConfigDict, workdir: str, step: int | None = None,
                     ) -> tuple[Any, int, Setup]:
  """(the full params of `step` (default: the latest) of the run in workdir, step, setup): the
  trainable ones from its checkpoint, the frozen ones from where the config takes them, each in
  the dtype the prediction reads it in (bfloat16 where a bfloat16 model only casts it)."""
  folder = os.path.join(os.path.abspath(workdir), "checkpoints")
  if not os.path.isdir(folder):
    raise FileNotFoundError(f"no checkpoint under {folder}: train first "
                            "(python train.py --config=... --workdir=...)")
  data_sources.check_paths(config, data=())  # the base checkpoint only: predict reads no dataset
  ckpt = checkpoint.Checkpointer(folder, read_only=True)
  try:
    step = ckpt.latest_step() if step is None else int(step)
    if step is None or step not in ckpt.all_steps():
      raise FileNotFoundError(f"no checkpoint of step {step} under {folder}; there are "
                              f"{ckpt.all_steps()}" if step is not None else
                              f"no checkpoint under {folder}: train first")
    setup = make_setup(config, max(step, 1))
    pi3 = load_base(setup, config)
    _check_evaluable(ckpt.meta(step), _run_meta(config, pi3), folder, step)
    _, frozen = init_params(setup, config, trainable=False, pi3=pi3)
    trainable, _ = ckpt.restore_params(step, _trainable_as_read(setup, config))
  finally:
    ckpt.close()
  return optim.merge(trainable, frozen), step, setup


def _trainable_as_read(setup: Setup, config: ml_collections.ConfigDict) -> Any:
  """For inference, the trainable params' shapes with each leaf that the prediction only reads in
  a narrower dtype held in it, as `_frozen_as_read` holds the frozen ones: restored straight into
  them (Orbax casts as it reads, to the same bits as `astype`), a bfloat16 model's satellite clone
  is never in memory in float32 beside its cast. A float32 model is not traced."""
  task, trainable = setup.task, setup.state_shapes.params
  if task.kind != "metric" or jnp.dtype(task.model.pi3.compute_dtype) == jnp.float32:
    return trainable
  predict = lambda t, f, b: objective.predict(task.model, task.objective, optim.merge(t, f), b,
                                              localize=True)
  return _held_shapes(predict, trainable, setup.frozen_shapes,
                      pipeline.batch_shapes(evaluate.eval_data_config(config)))


def _train_item(state: TrainState) -> dict[str, jax.Array]:
  return {"step": state.step, "rng": state.rng, "bad_step": state.bad_step,
          "bad_terms": state.bad_terms}


def _check_finite(state: TrainState, task: Task, ckpt: checkpoint.Checkpointer) -> None:
  bad = int(state.bad_step)
  if bad < 0:
    return
  terms = [t for t, b in zip(task.terms, np.asarray(state.bad_terms)) if b]
  what = f"loss at step {bad}: {', '.join(terms)}" if terms else f"gradient at step {bad}"
  ckpt.wait()
  last = ckpt.latest_step()
  kept = ("no checkpoint had been written yet" if last is None else
          f"the last checkpoint (step {last}) is intact")
  raise FloatingPointError(
      f"non-finite {what}. Training stopped before saving or "
      f"evaluating anything of that step or later; {kept}.")


class ConfigError(ValueError):
  """A config that cannot run, found before anything is written or compiled; the message names
  the field (the command lines print it in one line)."""


class RunMismatchError(ConfigError):
  """A config that is not the one a run's checkpoints were made with (the message names what)."""


class DataExhaustedError(RuntimeError):
  """The training sources ended before config.total_steps (a finite config.data.num_epochs)."""


def _run_meta(config: ml_collections.ConfigDict, pi3: Any) -> dict[str, Any]:
  """What a checkpoint records of the config and base Pi3 that made it, and a resume or an
  evaluation checks."""
  return {**_config_meta(config), "base_fingerprint": checkpoint.fingerprint(pi3)}


def _config_meta(config: ml_collections.ConfigDict) -> dict[str, Any]:
  base = config.init.pi3_checkpoint
  return {"config": config.to_json_best_effort(),
          "pi3_checkpoint": os.path.abspath(base) if base else None}


# What a resumed run's config must share with its checkpoints' (blocks, and fields in them that
# may change: speed and memory only; data that moved; the base is compared by its fingerprint),
# and what an evaluation's must (the model it rebuilds around the checkpoint, and the satellite
# patch it was trained to read: the metres a patch pixel covers set the scale beta learns).
RESUME_MUST_MATCH = ("task", "seed", "data", "train_data", "optim", "model", "objective")
RESUME_MAY_CHANGE = ("data.num_threads", "data.prefetch_buffer_size", "data.worker_buffer_size",
                     "model.pi3.remat")
EVAL_MUST_MATCH = ("task", "model", "data.meters_per_pixel", "data.satellite_size",
                   "data.satellite_alignment")
EVAL_MAY_CHANGE = ("model.pi3.remat", "model.pi3.compute_dtype")


def _check_resumable(saved: dict, meta: dict, folder: str, step: int) -> None:
  """A run resumes only with what its checkpoints were trained with: the same frozen base, schedule
  length and config blocks that shape the trajectory; the error names the field. (Logging,
  checkpointing, evaluation and data folders may change.)"""
  where = f"the checkpoint of step {step} in {folder}"
  if saved.get("processes", meta.get("processes")) != meta.get("processes"):
    raise RunMismatchError(
        f"{where} was written by {saved['processes']} processes, each with its shard of the data "
        f"and its place in it; this run has {meta['processes']}: resume on "
        f"{saved['processes']}, or train in another workdir")
  if saved.get("total_steps", meta["total_steps"]) != meta["total_steps"]:
    raise RunMismatchError(
        f"{where} was trained for total_steps={saved['total_steps']} (its schedules run to it), "
        f"this config resolves to {meta['total_steps']}: resume with the run's total_steps, or "
        "train in another workdir")
  _check_same_run(saved, meta, where, RESUME_MUST_MATCH, RESUME_MAY_CHANGE,
                  "Resume with the config the run was trained with (DIR/config.json shows it), "
                  "or train in another workdir")


def check_trained_with(config: ml_collections.ConfigDict, saved: dict, folder: str,
                       step: int) -> None:
  """`_check_resumable` of `config` against a checkpoint's meta, the base's weights aside (their
  fingerprint needs them loaded): a sweep counts a run as finished only when it is this config's."""
  meta = {**_config_meta(config), "base_fingerprint": saved.get("base_fingerprint"),
          "total_steps": resolve_total_steps(config), "processes": jax.process_count()}
  _check_resumable(saved, meta, folder, step)


def _check_evaluable(saved: dict, meta: dict, folder: str, step: int) -> None:
  """An evaluation rebuilds the run's model around its checkpoint: the same base, task and model
  (its compute dtype may change), fed the satellite patches it was trained on."""
  _check_same_run(saved, meta, f"the checkpoint of step {step} in {folder}", EVAL_MUST_MATCH,
                  EVAL_MAY_CHANGE,
                  "Evaluate with the config the run was trained with (DIR/config.json shows it)")


def _check_same_run(saved: dict, meta: dict, where: str, must_match: tuple[str, ...],
                    may_change: tuple[str, ...], advice: str) -> None:
  # The config first: another model (a config of another dataset, say) also draws a random base
  # of other weights, and the fields it differs in say why.
  if "config" in saved:
    flat = lambda c: {k: v for k, v in _flatten(json.loads(c)).items()
                      if any(k == m or k.startswith(m + ".") for m in must_match)}
    old, new = flat(saved["config"]), flat(meta["config"])
    moved = lambda k: k.endswith((".root", "_dir"))  # where data lives, not what it is
    differ = sorted(k for k in set(old) | set(new)
                    if old.get(k) != new.get(k) and k not in may_change and not moved(k))
    if differ:
      raise RunMismatchError(f"{where} was trained with another config: " + "; ".join(
          f"config.{k} = {old.get(k)!r} there, {new.get(k)!r} now" for k in differ[:5]) +
          (f"; and {len(differ) - 5} more" if len(differ) > 5 else "") + f". {advice}")
  if saved.get("base_fingerprint", meta["base_fingerprint"]) != meta["base_fingerprint"]:
    def base(m):
      seed = json.loads(m["config"]).get("seed") if "config" in m else "?"
      return repr(m["pi3_checkpoint"]) if m.get("pi3_checkpoint") else (
          f"a random base (config.seed = {seed})")
    message = (f"{where} was trained on {base(saved)}; this config's base, {base(meta)}, has "
               "other weights (checkpoint.fingerprint)")
    if base(saved) == base(meta) and not meta.get("pi3_checkpoint"):  # one seed, drawn otherwise
      message += (". A random base is drawn again from the seed on every start, and its bits can "
                  "differ with XLA_FLAGS, the jax version or the kind of machine: run where it "
                  "was trained, or train on a base read from a file (config.init.pi3_checkpoint)")
    elif base(saved) == base(meta):
      message += ": the file has changed since the run was trained"
    raise RunMismatchError(message)


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  """{"a.b.c": leaf} of a nested dict."""
  if not isinstance(tree, dict) or not tree:
    return {prefix: tree}
  return {k: v for key, sub in tree.items()
          for k, v in _flatten(sub, f"{prefix}.{key}" if prefix else key).items()}


def _truncate_log(path: str, step: int) -> None:
  """Drops a log's rows of steps after `step` (a run that died wrote them after its last save)."""
  if jax.process_index() != 0 or not os.path.exists(path):
    return
  rows = [r for r in writer.read_metrics(path) if r["step"] <= step]
  writer.write_whole(path, "".join(json.dumps(r) + "\n" for r in rows))  # the rows kept, if cut


def export_base(directory: str, task: Task, params: Any) -> None:
  """A trained base as a converted-Pi3 folder (params + pi3_config.json), what
  config.init.pi3_checkpoint of a metric run takes."""
  convert.save_converted(directory, task.model.pi3, params["ground"], overwrite=True)  # (makes it)
