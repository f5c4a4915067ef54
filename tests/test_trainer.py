"""satjax.trainer: stages and freezing as data, one trace per stage, updates in place, resume bit
for bit, sharding, two processes, non-finite stops, and configs that fail early.

Every run uses the synthetic smoke config (the smallest model that has every part), so the
persistent compilation cache serves the repeated programs: one straight run compiles, the resumed
and killed runs reuse it.
"""

import importlib
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax import checkpoint, objective, optim, sharding, sweep, trainer, writer
from satjax.data import BadSampleError, pipeline, sources
from satjax.models import pi3 as pi3_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "synthetic.py") + ":smoke"


def smoke(**overrides):
  """The smoke config (4 steps: 3 in stage 1, 1 in stage 2), unlocked, with overrides."""
  from configs import synthetic
  c = synthetic.get_config("smoke")
  c.eval.protocols = ()
  c.mesh_shape = (1, 1)  # batch 2: one device (the mesh tests take 8)
  c.checkpoint.every_steps = 1
  c.checkpoint.keep = 10
  for key, value in overrides.items():
    node = c
    *path, leaf = key.split(".")
    for name in path:
      node = node[name]
    node[leaf] = value
  return c


def checkpoint_params(workdir, step):
  ckpt = checkpoint.Checkpointer(os.path.join(workdir, "checkpoints"), read_only=True)
  params, meta = ckpt.restore_params(step)
  ckpt.close()
  return jax.tree.map(np.asarray, params), meta


def init_params(config):
  """Every parameter at initialisation (trainable and frozen), as numpy."""
  setup = trainer.make_setup(config, int(config.total_steps))
  state, frozen = trainer.init_state(setup, config)
  return jax.tree.map(np.asarray, optim.merge(state.params, frozen))


def groups_of(config, params):
  labels = optim.group_labels(optim.from_config(config.optim), params)
  out = {}
  for path, leaf in optim.flat(params).items():
    out.setdefault(labels[path], {})[path] = leaf
  return out


synthetic_source = sources.KINDS["synthetic"]()


class CorruptSynthetic:
  """The synthetic source with every eighth record unreadable, as a corrupt file would be: the
  smoke run skips some before and some after its step 2, so a resume has skips to count."""

  def __init__(self, **args):
    self._source = synthetic_source(**args)

  def __len__(self):
    return len(self._source)

  def __getitem__(self, index):
    if index % 8 == 1:
      raise BadSampleError(f"synthetic/{index:06d}.png: truncated")
    return self._source[index]


SKIPPING = {"data.skip_bad_samples": True}


def with_corrupt_records(mp):
  mp.setitem(sources.KINDS, "synthetic", lambda: CorruptSynthetic)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
  """Four steps straight through both stages, a checkpoint after each, traces counted (after
  the process's compiled steps are dropped: another module may have compiled these)."""
  workdir = tmp_path_factory.mktemp("straight")
  trainer._COMPILED_STEPS.clear()
  traces = []
  real = objective.predict
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(objective, "predict", lambda *a, **k: (traces.append(1), real(*a, **k))[1])
    with_corrupt_records(mp)
    trainer.train_and_evaluate(smoke(**SKIPPING), str(workdir))
  return workdir, len(traces)


def test_stage_one_trains_its_groups_and_leaves_the_rest_bit_identical(straight):
  workdir, _ = straight
  config = smoke()
  init = groups_of(config, init_params(config))
  end1, meta = checkpoint_params(workdir, 3)  # stage 1 is steps [0, 3)
  assert meta["stage"] == "stage1" and meta["step"] == 3
  assert "ground" not in end1  # the frozen base is not written into checkpoints
  after = optim.flat(end1)
  for path, leaf in init["correction"].items():
    np.testing.assert_array_equal(after[path], leaf, err_msg=path)
  for group in ("clone", "metric"):
    moved = [p for p, leaf in init[group].items() if not np.array_equal(after[p], leaf)]
    assert len(moved) > len(init[group]) // 2, (group, len(moved), len(init[group]))


def test_stage_two_trains_only_the_correction(straight):
  workdir, _ = straight
  config = smoke()
  labels = optim.group_labels(optim.from_config(config.optim), init_params(config))
  end1, end2 = (optim.flat(checkpoint_params(workdir, s)[0]) for s in (3, 4))
  for path in end1:
    same = np.array_equal(end1[path], end2[path])
    # The fusion's correction_* part is behind D_dX's zero init at stage 2's first step: it learns
    # from the second on (test_satmetric: every fusion leaf trains in its stage).
    if labels[path] != "correction" or path.startswith("correction_head/"):
      assert same == (labels[path] != "correction"), path


def test_one_trace_per_stage(straight):
  _, traces = straight
  assert traces == 2  # stage 1 and stage 2, both compiled before the first step; no retrace


def test_logs_and_config_are_written(straight):
  workdir, _ = straight
  rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2, 3, 4]
  assert [r["stage"] for r in rows] == ["stage1"] * 3 + ["stage2"]
  for key in ("loss", "scale", "rot", "trans", "triplet", "points", "grad_norm", "lr/metric",
              "lr/clone", "lr/correction", "steps_per_s", "eta_s", "num_skipped"):
    assert key in rows[-1], key
  assert rows[-1]["lr/metric"] == 0 and rows[0]["lr/correction"] == 0
  assert json.loads((workdir / "config.json").read_text())["task"] == "metric"
  assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))


def test_resume_is_bit_identical(straight, tmp_path, monkeypatch):
  """Parameters, logs and the schedule continue as if never stopped; a resume builds only the
  frozen params (the trainable state is read into its shapes, never held twice) and refuses a
  config that would change the run's trajectory."""
  workdir, _ = straight
  with_corrupt_records(monkeypatch)
  trainer.train_and_evaluate(smoke(**SKIPPING), str(tmp_path), stop_after=2)
  assert checkpoint.Checkpointer(tmp_path / "checkpoints", read_only=True).latest_step() == 2
  with pytest.raises(ValueError, match=r"config.optim.groups.metric.learning_rate = 0.0\d+ there, "
                                       r"1.0 now"):
    trainer.train_and_evaluate(
        smoke(**SKIPPING, **{"optim.groups.metric.learning_rate": 1.0}), str(tmp_path))
  # What a run that died before its next save wrote: rows the resumed run must not keep, the
  # last one cut short by the kill.
  for name in ("metrics.jsonl", "eval_metrics.jsonl"):
    with open(tmp_path / name, "a") as f:
      f.write(json.dumps({"step": 3, "loss": -1.0}) + "\n" + '{"step": 3, "lo')
  for events in (tmp_path / "tensorboard").iterdir():  # a kill loses what was not flushed yet
    events.write_bytes(b"")
  monkeypatch.setattr(trainer, "init_state", None)  # a resume must not build a trainable state
  monkeypatch.setattr(trainer, "jit_train_step", None)  # nor compile what `straight` compiled
  trainer.train_and_evaluate(smoke(**SKIPPING), str(tmp_path))
  want, got = checkpoint_params(workdir, 4)[0], checkpoint_params(tmp_path, 4)[0]
  jax.tree.map(np.testing.assert_array_equal, got, want)
  rows = lambda d: [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
  keep = ("step", "stage", "loss", "grad_norm", "num_skipped")
  assert [{k: r[k] for k in keep} for r in rows(tmp_path)] == [
      {k: r[k] for k in keep} for r in rows(workdir)]
  skipped = [r["num_skipped"] for r in rows(workdir)]
  assert 0 < skipped[1] < skipped[-1], skipped  # skips before and after the resume, all counted
  assert (tmp_path / "eval_metrics.jsonl").read_text() == ""
  # TensorBoard shows the rows metrics.jsonl keeps, once: the first run's events are hidden and
  # its kept rows written again, so none is lost with the events it had not flushed.
  from conftest import tensorboard_scalars  # (here: the subprocess scripts import this module)
  assert [s for tag, s in tensorboard_scalars(tmp_path / "tensorboard") if tag == "loss"] == [
      1, 2, 3, 4]


def test_a_run_killed_before_its_first_save_leaves_no_tensorboard_steps_behind(tmp_path):
  """It starts again from step 0: metrics.jsonl drops the dead run's rows, TensorBoard hides
  them (a START at step 1), not a second curve over the new one."""
  from conftest import tensorboard_scalars
  dead = writer.MetricWriter(tmp_path)  # what the run killed at step 2 had logged
  for step in (1, 2):
    dead.write(step, {"loss": -1.0})
  dead.close()
  trainer.train_and_evaluate(smoke(), str(tmp_path), stop_after=1)
  assert [r["step"] for r in writer.read_metrics(tmp_path / "metrics.jsonl")] == [1]
  assert [s for tag, s in tensorboard_scalars(tmp_path / "tensorboard") if tag == "loss"] == [1]


def test_a_resume_checks_the_base_by_its_values_and_allows_moved_data():
  config = json.dumps({"seed": 0, "data": {"batch_size": 2, "meters_per_pixel": 0.2},
                       "train_data": {"a": {"args": {"root": "/old", "satmap_dir": "/old/sat"}}},
                       "eval": {"batch_size": 8}})
  saved = {"base_fingerprint": "ab", "pi3_checkpoint": "/x/model.safetensors", "total_steps": 10,
           "config": config}
  moved = json.loads(config)
  moved["train_data"]["a"]["args"].update(root="/new", satmap_dir="/new/sat")
  moved["eval"]["batch_size"] = 4
  now = {**saved, "pi3_checkpoint": "/y/model.safetensors", "config": json.dumps(moved)}
  trainer._check_resumable(saved, now, "ckpts", 5)  # the same base elsewhere, data moved
  with pytest.raises(ValueError, match="written by 2 processes, each with its shard of the data "
                                       "and its place in it; this run has 1: resume on 2"):
    trainer._check_resumable({**saved, "processes": 2}, {**now, "processes": 1}, "ckpts", 5)
  with pytest.raises(ValueError, match="total_steps=10 .* resolves to 12"):
    trainer._check_resumable(saved, {**now, "total_steps": 12}, "ckpts", 5)
  with pytest.raises(ValueError, match="trained on '/x/model.safetensors'; this config's base, "
                                       "'/y/model.safetensors', has other weights"):
    trainer._check_resumable(saved, {**now, "base_fingerprint": "cd"}, "ckpts", 5)
  random = {**saved, "pi3_checkpoint": ""}  # one seed drawn under other XLA flags
  with pytest.raises(ValueError, match=r"trained on a random base \(config.seed = 0\); .* has "
                                       r"other weights .*drawn again from the seed.*XLA_FLAGS"):
    trainer._check_resumable(random, {**random, "base_fingerprint": "cd"}, "ckpts", 5)
  # A config of another model (another dataset's, say) draws a random base of other weights too:
  # the fields say why, not the XLA flags.
  other = json.loads(config)
  other["model"] = {"pi3": {"dec_depth": 8}}
  random = {**random, "config": json.dumps({**other, "model": {"pi3": {"dec_depth": 4}}})}
  with pytest.raises(ValueError, match="config.model.pi3.dec_depth = 4 there, 8 now") as info:
    trainer._check_evaluable(random, {**random, "base_fingerprint": "cd",
                                      "config": json.dumps(other)}, "ckpts", 5)
  assert "XLA_FLAGS" not in str(info.value)
  with pytest.raises(ValueError, match=r"'/x/model.safetensors', has other weights "
                                       r"\(checkpoint.fingerprint\): the file has changed") as info:
    trainer._check_resumable(saved, {**saved, "base_fingerprint": "cd"}, "ckpts", 5)
  assert "random base" not in str(info.value)
  moved["data"]["batch_size"] = 4
  with pytest.raises(ValueError,
                     match="step 5 in ckpts .* config.data.batch_size = 2 there, 4 now"):
    trainer._check_resumable(saved, {**now, "config": json.dumps(moved)}, "ckpts", 5)
  trainer._check_evaluable(saved, {**now, "config": json.dumps(moved)}, "ckpts", 5)  # eval may
  moved["data"]["meters_per_pixel"] = 0.4  # but not read patches of another ground resolution
  with pytest.raises(ValueError, match="config.data.meters_per_pixel = 0.2 there, 0.4 now"):
    trainer._check_evaluable(saved, {**now, "config": json.dumps(moved)}, "ckpts", 5)
  moved["model"] = {f"field{i}": i for i in range(7)}  # many fields: the first five, then a count
  with pytest.raises(ValueError, match=r"config.model.field3 = None there, 3 now; and 3 more\. "
                                       r"Evaluate with the config"):
    trainer._check_evaluable(saved, {**now, "config": json.dumps(moved)}, "ckpts", 5)


def test_training_ends_with_the_last_stage_that_trains_something():
  """The nocorrection ablation has no correction: its stage 2 would only run forwards."""
  config = smoke(total_steps=10, **{"model.use_correction": False})
  assert trainer.trained_until(trainer.make_setup(config, 10)) == 8
  assert trainer.trained_until(trainer.make_setup(smoke(total_steps=10), 10)) == 10
  config.optim.stages = (("stage2", 0.2), ("stage1", 0.8))
  with pytest.raises(ValueError, match=r"\['stage2'\] .* before a stage that does"):
    trainer.trained_until(trainer.make_setup(config, 10))
  config.optim.stages = (("stage1", 1.0), ("stage2", 0.0))  # a stage without steps is no stage
  assert trainer.trained_until(trainer.make_setup(config, 10)) == 10
  config.optim.stages = (("stage1", 0.0), ("stage2", 1.0))
  with pytest.raises(ValueError, match="no stage .* with steps trains a parameter"):
    trainer.trained_until(trainer.make_setup(config, 10))


def test_a_batch_the_devices_do_not_divide_is_refused_naming_the_field():
  with pytest.raises(ValueError, match=r"config.data.batch_size \(6\) must be divisible by the "
                                       r"8 devices"):
    trainer.lower_train_step(smoke(**{"data.batch_size": 6, "mesh_shape": (8, 1)}))


def test_a_config_that_cannot_run_is_refused_before_anything_is_written(tmp_path):
  workdir = tmp_path / "run"
  for overrides, says in (
      ({"log_every_steps": 0}, r"config.log_every_steps must be >= 1, got 0"),
      ({"checkpoint.every_steps": -1}, r"config.checkpoint.every_steps must be >= 1, got -1"),
      ({"total_steps": 0}, r"config.total_steps = 0: nothing to train"),
      ({"total_steps": -1, "data.batch_size": 400},  # 16 scenes x 20 noise epochs
       r"config.total_steps = -1 \(one pass\) is no step: .* 320 samples, fewer than "),
      ({"mesh_shape": (2, 1), "eval.protocols": ("localization",), "eval.batch_size": 3},
       r"config.eval.batch_size \(3\) must be divisible by the 2 devices"),
      ({"mesh_shape": (3, 1)}, r"config.data.batch_size \(2\) must be divisible by the 3 dev"),
      ({"data.batch_size": -2}, r"config.data.batch_size must be >= 1 samples, got -2"),
      ({"data.batch_size": 0}, r"config.data.batch_size must be >= 1 samples, got 0"),
      ({"data.batch_size": 0, "total_steps": -1}, r"data.batch_size must be >= 1 samples, got 0"),
      ({"data.satellite_size": 0}, r"config.data.satellite_size must be >= 1 pixels, got 0"),
      ({"train_data.synthetic.weight": 0.0},
       r"config.train_data.synthetic.weight must be a finite number > 0 .*, got 0.0"),
      ({"train_data.synthetic.args.num_sample": 4},  # a typo in a config file's source args
       r"config.train_data.synthetic.args: SyntheticSource takes no \['num_sample'\]; it takes "
       r"\['split', 'num_samples', "),
      ({"train_data.synthetic.args": {"num_samples": 4}},  # no split: a TypeError naming no block
       r"config.train_data.synthetic.args: SyntheticSource needs \['split'\]"),
      ({"train_data.synthetic.args.epochs": 0},
       r"config.train_data.synthetic: synthetic: epochs must be a whole number >= 1, got 0"),
      ({"eval.protocols": ("localization",), "eval.batch_size": 0},
       r"config.eval.batch_size must be >= 1 samples, got 0"),
      ({"mesh_shape": (-1, 3)}, r"mesh \(-1, 3\): 8 devices are not divisible by 3"),
      ({"data.image_size": (30, 56)}, r"config.data.image_size = \(30, 56\): Pi3 needs "
                                      r"multiples of its patch, 14 px"),
      ({"model.satellite_input_size": 20},
       r"config.model: satellite_input_size must be a multiple of 14"),
      ({"model.beta_prior": 0.0}, r"config.model: beta_prior must be a finite number > 0"),
      ({"model.pi3.compute_dtype": "bf16"}, r"config.model: Pi3Config.compute_dtype must be"),
      ({"eval.protocols": ("localization",), "eval.baselines": {"Other": str(tmp_path / "x.npz")}},
       r"config.eval.baselines.Other = '.*x.npz': no such file"),
      ({"init.pi3_checkpoint": str(tmp_path)}, r"holds no pi3_config.json: not a converted Pi3")):
    with pytest.raises(trainer.ConfigError, match=says):
      trainer.train_and_evaluate(smoke(**overrides), str(workdir))
    assert not workdir.exists(), overrides


def test_a_workdir_that_cannot_be_written_is_refused_in_one_line(tmp_path):
  """A workdir below a file: Orbax's makedirs raised NotADirectoryError through train.py."""
  (tmp_path / "file").write_text("")
  with pytest.raises(trainer.ConfigError, match=r"workdir .*file/run: cannot write .*file/run: "
                                                r"Not a directory"):
    trainer.train_and_evaluate(smoke(), str(tmp_path / "file" / "run"))


def test_data_that_runs_out_stops_naming_it_and_the_save_in_flight_completes(tmp_path):
  """Two batches for four steps: step 2's save has started when the third batch is missing. It
  completes (an error after a save used to leave a temporary folder), so a resume starts there."""
  config = smoke(**{"train_data.synthetic.args.num_samples": 4,
                    "train_data.synthetic.args.epochs": 1, "data.num_epochs": 1})
  with pytest.raises(trainer.DataExhaustedError, match=r"ran out before step 3 of 4: config.data."
                     r"num_epochs = 1 passes over the 4 training samples; .* saved is complete"):
    trainer.train_and_evaluate(config, str(tmp_path))
  assert sorted(os.listdir(tmp_path / "checkpoints")) == ["1", "2"]
  params, meta = checkpoint_params(tmp_path, 2)
  assert meta["step"] == 2


class BadTail(CorruptSynthetic):
  """Six records, the last two unreadable: with batches of 2 in order, the third batch has no
  sample, only padding."""

  def __getitem__(self, index):
    if index >= 4:
      raise BadSampleError(f"synthetic/{index:06d}.png: truncated")
    return self._source[index]


def test_a_stream_ending_in_bad_samples_stops_at_the_same_step_straight_or_resumed(tmp_path,
                                                                                   monkeypatch):
  # The straight run's iterator pads a batch for the bad tail (its samples were counted), the
  # resumed one has no sample to pad with: neither trains a step on padding, both stop at step 3.
  monkeypatch.setitem(sources.KINDS, "synthetic", lambda: BadTail)
  config = lambda: smoke(**SKIPPING, **{
      "train_data.synthetic.args.num_samples": 6, "train_data.synthetic.args.epochs": 1,
      "data.num_epochs": 1, "data.shuffle": False, "data.drop_remainder": False})
  straight, resumed = tmp_path / "straight", tmp_path / "resumed"
  trainer.train_and_evaluate(config(), str(resumed), stop_after=2)
  for workdir in (straight, resumed):
    with pytest.raises(trainer.DataExhaustedError, match="ran out before step 3 of 4"):
      trainer.train_and_evaluate(config(), str(workdir))
  assert sorted(os.listdir(straight / "checkpoints")) == ["1", "2"]
  jax.tree.map(np.testing.assert_array_equal, checkpoint_params(resumed, 2)[0],
               checkpoint_params(straight, 2)[0])


def test_hosts_stop_together_when_one_runs_out(tmp_path, monkeypatch):
  # Finite data on several hosts: this host still has batches, another has none left (a shard a
  # record shorter, or more bad samples skipped): it must not step into a collective alone.
  config = smoke(**{"data.num_epochs": 1})
  monkeypatch.setattr(sources, "sum_over_hosts", lambda value: int(value) + 1)  # another: out
  with pytest.raises(trainer.DataExhaustedError, match="ran out before step 1 of 4"):
    trainer.train_and_evaluate(config, str(tmp_path))


def test_a_run_killed_while_evaluating_evaluates_that_step_when_resumed(tmp_path, monkeypatch):
  """A periodic evaluation runs after its step's save: a run that dies in it resumes past that
  step, so the resume evaluates it first, once; a run stopped at an evaluation step (stop_after)
  evaluates it too."""
  with_corrupt_records(monkeypatch)
  evaluated = []

  def evaluate(config, workdir, params, step, mesh, log):
    evaluated.append(step)
    if evaluated == [1, 2]:
      raise KeyboardInterrupt  # preempted while evaluating step 2
    log.write(step, {"x": float(step)}, "eval_metrics.jsonl")
    return {}

  monkeypatch.setattr(trainer, "_evaluate", evaluate)
  config = lambda: smoke(**SKIPPING, eval_every_steps=1, **{"eval.protocols": ("localization",)})
  with pytest.raises(KeyboardInterrupt):
    trainer.train_and_evaluate(config(), str(tmp_path))
  for _ in range(2):  # the second call finds step 3 trained and evaluated: nothing to do
    trainer.train_and_evaluate(config(), str(tmp_path), stop_after=3)
  assert evaluated == [1, 2, 2, 3]
  rows = [json.loads(line) for line in (tmp_path / "eval_metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in rows] == [1, 2, 3]


KILL_DURING_SAVE = textwrap.dedent("""
    import os, sys, threading
    sys.path.insert(0, {repo!r})
    from satjax import checkpoint, trainer
    from tests.test_trainer import SKIPPING, CorruptSynthetic, smoke
    from satjax.data import sources
    sources.KINDS["synthetic"] = lambda: CorruptSynthetic
    real = checkpoint.Checkpointer.save
    def save(self, step, *args, **kwargs):
      real(self, step, *args, **kwargs)
      if step == 3:  # the asynchronous write of step 3 has started: die in the middle of it
        os._exit(17)
    checkpoint.Checkpointer.save = save
    trainer.train_and_evaluate(smoke(**SKIPPING), sys.argv[1])
""")


def test_a_process_killed_while_saving_resumes_from_the_previous_checkpoint(straight, tmp_path,
                                                                           monkeypatch):
  workdir, _ = straight
  with_corrupt_records(monkeypatch)
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  run = subprocess.run([sys.executable, "-c", KILL_DURING_SAVE.format(repo=str(REPO)),
                        str(tmp_path)], env=env, capture_output=True, text=True, timeout=600)
  assert run.returncode == 17, run.stderr[-3000:]
  latest = checkpoint.Checkpointer(tmp_path / "checkpoints", read_only=True).latest_step()
  assert latest in (2, 3)  # 3 only if the write had finished; a torn one is never "latest"
  trainer.train_and_evaluate(smoke(**SKIPPING), str(tmp_path))
  jax.tree.map(np.testing.assert_array_equal, checkpoint_params(tmp_path, 4)[0],
               checkpoint_params(workdir, 4)[0])


class HugeDepth(CorruptSynthetic):
  """Depth maps from the third record on 1e30 times too far: finite, so the pipeline passes them,
  but the scale loss of the batch they are in overflows (a corrupt file can do that)."""

  def __getitem__(self, index):
    sample = self._source[index]
    return {**sample, "depth": sample["depth"] * np.float32(1e30)} if index >= 2 else sample


def test_a_non_finite_loss_stops_naming_the_step_and_keeps_the_last_checkpoint(tmp_path,
                                                                             monkeypatch):
  # The model of the other runs here, so its steps are compiled already.
  monkeypatch.setitem(sources.KINDS, "synthetic", lambda: HugeDepth)
  config = smoke(**{"data.shuffle": False})  # the second batch holds records 2 and 3
  with pytest.raises(FloatingPointError, match=r"non-finite loss at step 1: scale") as info:
    trainer.train_and_evaluate(config, str(tmp_path))
  assert "the last checkpoint (step 1) is intact" in str(info.value)
  assert checkpoint.Checkpointer(tmp_path / "checkpoints", read_only=True).latest_step() == 1
  params, _ = checkpoint_params(tmp_path, 1)
  assert all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(params))


def test_the_non_finite_message_says_when_no_checkpoint_exists_yet(tmp_path):
  task = trainer.make_task(smoke())
  state = trainer.TrainState(step=jnp.int32(1), params={}, opt_state={},
                             rng=jnp.zeros(2, jnp.uint32), bad_step=jnp.int32(0),
                             bad_terms=jnp.ones(len(task.terms), bool))
  ckpt = checkpoint.Checkpointer(tmp_path / "checkpoints", read_only=True)
  with pytest.raises(FloatingPointError, match="step 0: .*no checkpoint had been written yet"):
    trainer._check_finite(state, task, ckpt)
  ckpt.close()


def test_closing_a_checkpointer_waits_for_the_deletion_of_torn_saves_it_started(tmp_path):
  """Opening one writable deletes torn saves' folders in the background. Orbax's close did not
  wait for it, and the next writable one opened on the folder (a rerun, in this process, of a
  run that stopped before its first save) deleted them beside it: its first save failed on a
  file the first had removed (FileNotFoundError in rmtree)."""
  torn = tmp_path / "3.orbax-checkpoint-tmp"
  for i in range(50):  # enough files that deleting them outlasts a close that does not wait
    (torn / f"d{i}").mkdir(parents=True)
    for j in range(100):
      (torn / f"d{i}" / f"f{j}").touch()
  checkpoint.Checkpointer(tmp_path).close()
  assert not torn.exists()
  ckpt = checkpoint.Checkpointer(tmp_path)
  x = {"w": jnp.ones(3)}
  ckpt.save(1, x, x, {"step": jnp.int32(1)}, None, {})
  ckpt.close()
  assert sorted(os.listdir(tmp_path)) == ["1"]


def test_a_run_stopped_before_its_first_save_closes_its_checkpoints(tmp_path, monkeypatch):
  """An error after the checkpoints were opened and before the loop (a step folder without its
  items, as here; a compile error; Ctrl-C) left them open, Orbax's deletion of torn saves going
  on: a rerun in the process, once the folder was deleted as the message says, raced it."""
  opened = []

  class Recorded(checkpoint.Checkpointer):
    def __init__(self, *args, **kwargs):
      super().__init__(*args, **kwargs)
      self.closed = False
      opened.append(self)

    def close(self):
      super().close()
      self.closed = True

  monkeypatch.setattr(checkpoint, "Checkpointer", Recorded)
  iterators, build = [], pipeline.build_dataset  # and its data: threads, worker processes
  monkeypatch.setattr(pipeline, "build_dataset", lambda *a, **k: RecordedData(
      build(*a, **k), iterators))
  (tmp_path / "checkpoints" / "9").mkdir(parents=True)
  with pytest.raises(checkpoint.IncompleteCheckpointError, match="checkpoints/9 is not a complete"):
    trainer.train_and_evaluate(smoke(), str(tmp_path))
  assert opened and all(c.closed for c in opened)
  assert len(iterators) == 1
  with pytest.raises(ValueError, match="closed"):  # what grain says of a closed iterator
    next(iterators[0])


class RecordedData:
  def __init__(self, dataset, iterators):
    self._dataset, self._iterators = dataset, iterators

  def __iter__(self):
    self._iterators.append(iter(self._dataset))
    return self._iterators[-1]


def test_a_log_rewritten_on_a_full_disk_keeps_its_rows(tmp_path, monkeypatch):
  """A resume drops the rows that a dead run wrote after its last save by writing the log again.
  A disk that filled (or a kill) in the middle left the file cut short: the rows of the steps
  before the resume, which the run trusts to be there, were lost with it."""
  from conftest import fill_the_disk
  path = tmp_path / "metrics.jsonl"
  text = "".join(json.dumps({"step": s, "loss": 1.0 / s}) + "\n" for s in range(1, 5))
  path.write_text(text)
  with pytest.MonkeyPatch.context() as mp:
    fill_the_disk(mp, trainer, writer)
    with pytest.raises(OSError, match="No space left"):
      trainer._truncate_log(str(path), 2)
  assert path.read_text() == text and os.listdir(tmp_path) == ["metrics.jsonl"]
  trainer._truncate_log(str(path), 2)
  assert path.read_text() == text[:text.index('{"step": 3')]
  assert os.listdir(tmp_path) == ["metrics.jsonl"]
  # So is config.json, what the run trained with: a resume's rewrite of it, cut short, lost it.
  log = writer.MetricWriter(tmp_path / "run")
  try:
    log.write_config(smoke())
    config = (tmp_path / "run" / "config.json").read_text()
    with pytest.MonkeyPatch.context() as mp:
      fill_the_disk(mp, writer)
      with pytest.raises(OSError, match="No space left"):
        log.write_config(smoke(seed=1))
  finally:
    log.close()
  assert (tmp_path / "run" / "config.json").read_text() == config
  assert sorted(os.listdir(tmp_path / "run")) == ["config.json", "tensorboard"]


def base_config(mesh_shape):
  """Stage 0 of the smoke config (the Pi3 base with Pi3's own loss, all of it trained: the regex
  says so), one step of a batch of 8 on `mesh_shape`."""
  from configs import synthetic
  c = synthetic.get_config("base,smoke")
  c.data.batch_size = 8
  c.mesh_shape, c.total_steps = mesh_shape, 1
  # Adam's first step is lr * g / (|g| + eps): with the default eps every gradient, however small,
  # moves its parameter by about lr, so the meshes' different summation orders (a random Pi3's
  # camera-head SVD makes some gradients sensitive to them) would show far above 1e-5. With
  # eps = 1 the step is about lr * g: still the whole train step, but well conditioned.
  c.optim.eps = 1.0
  return c


def _one_step(workdir, mesh_shape):
  config = base_config(mesh_shape)
  trainer.train_and_evaluate(config, str(workdir))
  target = trainer.make_setup(base_config((1, 1)), 1).state_shapes.params  # restored on 1 device
  ckpt = checkpoint.Checkpointer(os.path.join(workdir, "checkpoints"), read_only=True)
  params, _ = ckpt.restore_params(1, target)
  ckpt.close()
  return jax.tree.map(np.asarray, params)


@pytest.fixture(scope="module")
def one_device_run(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("mesh11")
  return workdir, _one_step(workdir, (1, 1))


@pytest.fixture(scope="module")
def one_device_step(one_device_run):
  return one_device_run[1]


def test_a_sweep_counts_a_base_run_finished_once_its_export_is_whole(one_device_run):
  workdir = one_device_run[0]
  run = sweep.Run("base", (), base_config((1, 1)), str(workdir))
  assert sweep.is_finished(run)
  params = workdir / "pi3" / "params"
  cut_short = params.with_name("params.orbax-checkpoint-tmp-1")  # what a kill mid-save leaves
  params.rename(cut_short)
  try:
    assert not sweep.is_finished(run)
  finally:
    cut_short.rename(params)
  # A training save torn by a kill: asking reads, and leaves its folder to the run that resumes
  # (a second deletion of it at once, started by a writable reader, raced the run's and failed).
  torn = workdir / "checkpoints" / "7.orbax-checkpoint-tmp" / "params"
  torn.mkdir(parents=True)
  try:
    assert sweep.is_finished(run)
    time.sleep(1)  # a deletion in the background would have run by now
    assert torn.is_dir()
  finally:
    shutil.rmtree(torn.parent, ignore_errors=True)
  other = base_config((1, 1))
  other.seed = 3
  with pytest.raises(trainer.RunMismatchError, match=r"config.seed = 0 there, 3 now"):
    sweep.is_finished(sweep.Run("base", (), other, str(workdir)))


TWO_PROCESSES = textwrap.dedent("""
    import os, sys, time
    os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=4"
    sys.path.insert(0, {repo!r})
    import jax
    from satjax import trainer
    trainer.initialize_distributed("127.0.0.1:{port}", 2, int(sys.argv[1]))
    if sys.argv[1] == "1":  # this host compiles 35 s slower (a gloo collective waits 30 s)
      compile = jax.stages.Lowered.compile
      jax.stages.Lowered.compile = lambda *a, **k: (compile(*a, **k), time.sleep(35))[0]
    from tests.test_trainer import base_config
    trainer.train_and_evaluate(base_config((4, 2)), sys.argv[2] + "/run")
    # Where process 0 alone cannot write (the step is compiled already): both hosts stop there.
    from satjax import writer
    def cannot_write(self, step, row, filename="metrics.jsonl"):
      raise OSError(28, "No space left on device")
    for case in ("config", "row", "export"):
      kept = writer.MetricWriter.write
      if case == "row" and sys.argv[1] == "0":
        writer.MetricWriter.write = cannot_write
      try:
        trainer.train_and_evaluate(base_config((4, 2)), f"{{sys.argv[2]}}/{{case}}")
      except Exception as e:
        print("RAISED", case, type(e).__name__, e, flush=True)
      writer.MetricWriter.write = kept
""")


def test_two_processes_on_a_data_and_fsdp_mesh_train_like_one(one_device_step, tmp_path):
  """A (4, 2) mesh over two hosts of 4 devices: the data axis across them, the fsdp axis within;
  one step of the base (the ground Pi3 trained) equals the one-device step.

  Then, in the same processes, where process 0 alone cannot write (config.json a folder; the
  disk full at the first row of the logs; the exported base's pi3_config.json a folder): it
  raised, while the other host went on to wait for it (in a barrier, the step's collectives)
  until JAX's shutdown barrier aborted both minutes later, the other host's error naming no
  cause. Now both stop there, saying why, and can go on to the next run."""
  from conftest import free_port
  port = free_port()
  env = {**os.environ, "PYTHONPATH": str(REPO), "XLA_FLAGS": " ".join(
      f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)}
  (tmp_path / "config" / "config.json").mkdir(parents=True)
  (tmp_path / "export" / "pi3" / "pi3_config.json").mkdir(parents=True)
  script = TWO_PROCESSES.format(repo=str(REPO), port=port)
  procs = [subprocess.Popen([sys.executable, "-c", script, str(i), str(tmp_path)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
           for i in range(2)]
  try:
    outs = [p.communicate(timeout=900)[0] for p in procs]
  finally:  # hosts that wait for each other in vain would outlive the test
    for p in procs:
      p.kill()
  for p, out in zip(procs, outs):
    assert p.returncode == 0, out[-3000:]
  said = [[line for line in out.splitlines() if line.startswith("RAISED ")] for out in outs]
  config, row, export = (tmp_path / "config", tmp_path / "row", tmp_path / "export" / "pi3")
  assert said[0] == [
      f"RAISED config IsADirectoryError [Errno 21] Is a directory: '{config / 'config.json'}."
      f"partial' -> '{config / 'config.json'}'",
      "RAISED row OSError [Errno 28] No space left on device",
      f"RAISED export IsADirectoryError [Errno 21] Is a directory: '{export / 'pi3_config.json'}'"]
  assert said[1] == [
      f"RAISED config FailedElsewhereError writing the logs in {config} failed on host(s) [0] "
      "(their log says why)",
      f"RAISED row FailedElsewhereError writing {row / 'metrics.jsonl'} failed on host(s) [0] "
      "(their log says why)",
      f"RAISED export FailedElsewhereError writing {export}/pi3_config.json failed on host 0 "
      "(its log says why)"]
  target = trainer.make_setup(base_config((1, 1)), 1).state_shapes.params
  ckpt = checkpoint.Checkpointer(tmp_path / "run" / "checkpoints", read_only=True)
  got = jax.tree.map(np.asarray, ckpt.restore_params(1, target)[0])
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-5), got,
               one_device_step)
  # The regex list trains the ground Pi3 here: it moved.
  init = init_params(base_config((1, 1)))["ground"]
  moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(got["ground"]),
                                                     jax.tree.leaves(init))]
  assert sum(moved) > len(moved) // 2


def test_frozen_parameters_cost_no_backward():
  """The train step differentiates only what the config trains: freezing the ground Pi3 removes
  its backward (about twice its forward) from the program, training it adds it back."""
  cost = {}
  for name, rules in (("frozen", None), ("trained", ((r"^ground/", "clone"),))):
    config = smoke(**{"total_steps": 1, "optim.stages": (("stage1", 1.0),),
                      "optim.groups.correction.stage": "stage1"})
    if rules:
      config.optim.param_groups = rules + tuple(config.optim.param_groups[1:])
    cost[name] = trainer.lower_train_step(config).cost_analysis()["flops"]
  from satjax.models.pi3 import Pi3
  config = smoke()
  task = trainer.make_task(config)
  B, N = config.data.batch_size, config.data.num_views
  images = jax.ShapeDtypeStruct((B, N, *config.data.image_size, 3), jnp.float32)
  pi3 = jax.eval_shape(trainer._pi3_init(task), jax.random.key(0))
  ground_forward = jax.jit(lambda p, x: Pi3(task.model.pi3).apply({"params": p}, x)).lower(
      pi3, images).cost_analysis()["flops"]
  assert cost["trained"] - cost["frozen"] > 1.5 * ground_forward, (cost, ground_forward)


def test_a_second_setup_of_a_config_traces_no_initialiser_again():
  """A run's initialisers (the random base, the params built from it, the AdamW moments) are
  traced once per setup in a process, as its steps are: a resume or a sweep's next run of the
  same model traces nothing again (JAX says each trace it makes), and still draws its seed."""
  traced = []
  listen = lambda event, secs, **info: traced.append(info.get("fun_name")) if (
      event == "/jax/core/compile/jaxpr_trace_duration") else None
  runs, counts = [], []
  for seed in (0, 0, 1):
    config = smoke(seed=seed, total_steps=7)  # a setup no other test here builds first
    setup = trainer.make_setup(config, int(config.total_steps))
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
      runs.append(jax.tree.map(np.asarray, trainer.init_state(setup, config)))
    finally:
      jax.monitoring.unregister_event_duration_listener(listen)
    counts.append(len(traced))
  assert {"build", "init_fn"} <= set(traced)  # what only this setup had to trace
  assert counts[0] == counts[-1], traced[counts[0]:]
  jax.tree.map(np.testing.assert_array_equal, runs[0], runs[1])
  kernel = lambda run: run[0].params["satellite"]["encoder"]["patch_embed"]["proj"]["kernel"]
  assert not np.array_equal(kernel(runs[0]), kernel(runs[2]))


def test_the_step_updates_parameters_and_moments_in_place():
  """The jitted step's only trainable-sized temporaries are the gradients: parameters and AdamW
  moments are written over their donated buffers (no new state held beside the old to select
  from, no second copy of the clipped gradients, no run-time branch around a group's update:
  each of those cost another trainable's bytes)."""
  width, hidden = 256, 1024
  leaf = lambda *shape, dtype=jnp.float32: jax.ShapeDtypeStruct(shape, dtype)
  params = {"mlp": {f"{i}": {"w1": leaf(width, hidden), "w2": leaf(hidden, width)}
                    for i in range(4)}}

  class Task:  # what the step asks of a task: a loss over the params, its terms
    terms = ("square",)

    def loss(self, params, batch, rng):
      x = batch["x"]
      for block in params["mlp"].values():
        x = x + jnp.tanh(x @ block["w1"]) @ block["w2"]
      loss = jnp.mean(x ** 2)
      return loss, {"square": (loss, jnp.float32(1))}

  optim_config = optim.from_config(smoke().optim)
  group = optim_config.groups[0][0]
  labels = {path: group for path in optim.flat(params)}
  tx = optim.make_optimizer(optim_config, labels, 10)
  state = trainer.TrainState(step=leaf(dtype=jnp.int32), params=params,
                             opt_state=jax.eval_shape(tx.init, params),
                             rng=leaf(2, dtype=jnp.uint32), bad_step=leaf(dtype=jnp.int32),
                             bad_terms=leaf(1, dtype=bool))
  setup = trainer.Setup(task=Task(), optim=optim_config, total_steps=10,
                        mesh=sharding.make_mesh((1, 1)), labels=labels, tx=tx, param_shapes=params,
                        state_shapes=state, frozen_shapes={})
  batch = {"x": leaf(8, width)}
  stage = dict(optim_config.groups)[group].stage
  memory = trainer.jit_train_step(setup, stage, batch).lower(
      state, {}, batch).compile().memory_analysis()
  trainable = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(params))
  assert memory.temp_size_in_bytes < 1.5 * trainable, memory.temp_size_in_bytes / trainable


def test_a_bfloat16_models_frozen_pi3_is_held_in_bfloat16_and_steps_the_same():
  """compute_dtype bfloat16: the frozen Pi3's leaves that the loss only reads in bfloat16 live in
  bfloat16 (half their memory, no cast per step), and the step is the one its float32 weights,
  cast on every call, give: to the bit."""
  import dataclasses

  config = smoke(**{"model.pi3.compute_dtype": "bfloat16"})
  setup = trainer.make_setup(config, int(config.total_steps))
  assert jnp.dtype(jnp.bfloat16) in {s.dtype for s in jax.tree.leaves(setup.frozen_shapes)}
  as_f32 = lambda s: jax.ShapeDtypeStruct(s.shape, jnp.float32, sharding=s.sharding)
  wide = dataclasses.replace(setup, frozen_shapes=jax.tree.map(as_f32, setup.frozen_shapes))
  batch, shapes = trainer.first_batch(config, setup.mesh)
  stage = setup.optim.stages[0][0]
  steps = []
  for s in (setup, wide):
    state, frozen = trainer.init_state(s, config)
    assert [a.dtype for a in jax.tree.leaves(frozen)] == [
        t.dtype for t in jax.tree.leaves(s.frozen_shapes)]
    steps.append(jax.tree.map(np.asarray, trainer.jit_train_step(s, stage, shapes)(
        state, frozen, batch)))
  jax.tree.map(np.testing.assert_array_equal, *steps)


@pytest.mark.parametrize("name", ["synthetic", "kitti", "nuscenes", "oxford"])
def test_every_config_builds_locks_and_rejects_typos(name):
  module = __import__(f"configs.{name}", fromlist=["get_config"])
  args = {"synthetic": ["", "base", "smoke", "ablation=nosat"],
          "kitti": ["", "variant=tiny", "ablation=nocorrection", "ablation=nosat,eval_on=nuscenes"],
          "nuscenes": ["", "variant=tiny,ablation=nosat", "eval_on=kitti"],
          "oxford": ["", "variant=tiny"]}[name]
  for arg in args:
    config = module.get_config(arg or None)
    config.lock()
    trainer.make_task(config)
    optim.from_config(config.optim)
    with pytest.raises(AttributeError):
      config.total_stepz = 3
    with pytest.raises(ValueError, match="unknown config argument"):
      module.get_config("varient=tiny")
    with pytest.raises(ValueError, match=r"'tyni': variant is one of (metric, base|large, tiny)"):
      module.get_config("tyni")  # a bare word is the variant, or a word like smoke


@pytest.mark.parametrize("name", ["kitti", "nuscenes", "oxford"])
def test_data_root_is_the_root_of_every_split_without_its_own(name):
  module = importlib.import_module(f"configs.{name}")
  config = module.get_config("variant=tiny")
  config.lock()  # as train.py has it: a split's root is a field the command line can set
  config.data_root = "/elsewhere"
  blocks = {(key, n): b for key in ("train_data", "eval_data") for n, b in config[key].items()}
  roots = lambda: {k: sources.source_args(config, b)["root"] for k, b in blocks.items()}
  assert len(blocks) > 1 and set(roots().values()) == {"/elsewhere"}, roots()
  (key, split), block = next(reversed(blocks.items()))
  block.args.root = "/only/here"
  assert roots()[key, split] == "/only/here" and config.data_root == "/elsewhere"
  assert set(roots().values()) == {"/elsewhere", "/only/here"}


@pytest.mark.parametrize("name, other, protocols", [
    ("kitti", "nuscenes", ("pointcloud", "ablation")),  # Tables 3 and 6
    ("nuscenes", "kitti", ("mono_depth", "video_depth"))])  # Tables 1 and 2
def test_eval_on_scores_a_run_on_the_other_dataset(name, other, protocols, tmp_path):
  """The paper's cross-dataset protocol: `<name>.py:eval_on=<other>` is what eval.py takes for a
  run of `<name>.py` (its model and patch) to score <other>'s own eval splits; it trains nothing."""
  module, theirs = (importlib.import_module(f"configs.{n}") for n in (name, other))
  meta = lambda c: {"config": c.to_json_best_effort(), "base_fingerprint": "ab",
                    "pi3_checkpoint": None}
  for variant in ("variant=large", "variant=tiny,ablation=nosat"):
    cross = module.get_config(f"{variant},eval_on={other}")
    trainer._check_evaluable(meta(module.get_config(variant)), meta(cross), "ckpts", 5)
    assert cross.eval_data.to_dict() == theirs.get_config(variant).eval_data.to_dict()
    assert cross.eval.protocols == protocols and cross.data_root == theirs.get_config().data_root
    # Their images whole, at their own size (no centre crop to ours), and their depth cap.
    assert cross.data.image_size == theirs.get_config(variant).data.image_size
    assert cross.data.image_size != module.get_config(variant).data.image_size
    assert cross.eval.max_depth == theirs.get_config(variant).eval.max_depth
    # One satellite frame for both datasets: the other's tiles come as its own runs read them.
    for key in ("satellite_size", "meters_per_pixel", "satellite_alignment"):
      assert cross.data[key] == theirs.get_config(variant).data[key], key
    with pytest.raises(ValueError, match="names no source: this config trains nothing.*eval.py"):
      sources.train_sources(cross)
  cross.data_root = str(tmp_path / "nowhere")  # its splits' root, as for the other's own config
  with pytest.raises(FileNotFoundError, match=f"config.data_root = .*nowhere.*{other}"):
    sources.check_paths(cross, data=("eval_data",))


def test_the_shipped_base_is_found_from_any_folder(tmp_path, monkeypatch):
  from configs import synthetic
  monkeypatch.chdir(tmp_path)
  sources.check_paths(synthetic.get_config())
  config = synthetic.get_config()
  config.init.pi3_checkpoint = "checkpoints/other"
  with pytest.raises(FileNotFoundError, match=f"relative to the current folder, {tmp_path}"):
    sources.check_paths(config)


def test_a_missing_dataset_root_stops_before_anything_compiles(tmp_path):
  from configs import kitti
  config = kitti.get_config("variant=tiny")
  config.data_root = str(tmp_path / "nowhere")
  with pytest.raises(FileNotFoundError, match="Cross-View KITTI.*--config.data_root=<root>"):
    trainer.train_and_evaluate(config, str(tmp_path / "run"))
  assert not (tmp_path / "run" / "checkpoints").exists()
  config.eval_data.test1.args.root = str(tmp_path / "x")
  config.data_root = str(tmp_path)
  with pytest.raises(FileNotFoundError, match="--config.eval_data.test1.args.root=<root>"):
    sources.check_paths(config)  # a split of its own root names its own field
  config = kitti.get_config()
  config.data_root = str(tmp_path)
  config.eval_data = {}
  with pytest.raises(FileNotFoundError, match="huggingface.co/yyfz233/Pi3"):
    trainer.train_and_evaluate(config, str(tmp_path / "run"))


def test_train_py_says_what_to_mend_in_one_line(tmp_path):
  run = lambda *args: subprocess.run(
      [sys.executable, str(REPO / "train.py"), f"--config={REPO / 'configs' / 'kitti.py'}:tiny",
       *args], env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
      timeout=300)
  out = run(f"--workdir={tmp_path / 'run'}", f"--config.data_root={tmp_path / 'nowhere'}")
  assert out.returncode == 1 and "train.py: config.data_root = " in out.stderr
  assert "Traceback" not in out.stderr and not (tmp_path / "run").exists(), out.stderr[-2000:]
  # A sample it cannot read (no skip_bad_samples, the default) is named, not a traceback.
  from conftest import dataset_roots
  kitti = shutil.copytree(dataset_roots()[0] / "kitti_cvl_mini", tmp_path / "kitti")
  for image in kitti.glob("raw_data/*/*/image_02/data/*.png"):
    image.write_bytes(image.read_bytes()[:300])
  out = run(f"--workdir={tmp_path / 'bad_data'}", f"--config.data_root={kitti}")
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
  assert re.fullmatch(rf"train.py: kitti\[\d+\]: {kitti}/raw_data/\S+/image_02/data/\d+.png: "
                      r"truncated PNG \(no IEND chunk\), 300 bytes",
                      out.stderr.strip().splitlines()[-1]), out.stderr[-2000:]
  # A cross-dataset evaluation config is for eval.py: said before its (missing) data is.
  cross = f"--config={REPO / 'configs' / 'kitti.py'}:variant=tiny,eval_on=nuscenes"
  out = subprocess.run([sys.executable, str(REPO / "train.py"), cross, f"--workdir={tmp_path}/run"],
                       env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                       timeout=300)
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
  assert out.stderr.strip().splitlines()[-1].startswith(
      "train.py: config.train_data names no source: this config trains nothing"), out.stderr[-500:]
  (tmp_path / "a_file").write_text("")
  out = run(f"--workdir={tmp_path / 'a_file'}")
  assert out.returncode == 1 and "is a file" in out.stderr and "Traceback" not in out.stderr
  # cli.parse_flags answers for every command line that takes a --config
  for program in (["train.py"], ["eval.py"], ["-m", "satjax.predict"]):
    out = subprocess.run(
        [sys.executable, *program, f"--config={SMOKE}", f"--workdir={tmp_path / 'run'}",
         "--config.data.imag_size=(1,2)"], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert last.endswith(".py: --config.data.imag_size: no such config field 'imag_size'; Did "
                         "you mean \"image_size\" instead of \"imag_size\"?"), (program, last)
  # A config that cannot run (trainer.ConfigError): one line, before any folder is made.
  out = subprocess.run([sys.executable, "train.py", f"--config={SMOKE}",
                        f"--workdir={tmp_path / 'run'}", "--config.log_every_steps=0"], cwd=REPO,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                       timeout=300)
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
  last = out.stderr.strip().splitlines()[-1]
  assert last == "train.py: config.log_every_steps must be >= 1, got 0", last
  assert not (tmp_path / "run").exists()
  # A process count or id alone would run one process by itself, every such one into one folder.
  for program in ("train.py", "eval.py"):
    out = subprocess.run([sys.executable, program, f"--config={SMOKE}",
                          f"--workdir={tmp_path / 'run'}", "--num_processes=2", "--process_id=1"],
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.strip().splitlines()[-1] == (
        f"{program}: --num_processes and --process_id need --coordinator_address=host:port "
        "(or --multihost, where JAX finds the cluster) to join the other processes")
    assert not (tmp_path / "run").exists()


def test_the_base_loads_from_model_safetensors_or_a_converted_folder(pi3_fixtures, tmp_path,
                                                                     monkeypatch):
  """init.pi3_checkpoint takes upstream's file as it is, or the folder the converter writes: the
  same frozen Pi3 either way, placed with the mesh's shardings, the loaded arrays donated to the
  params built from them (no second Pi3 held); the run's meta fingerprints the base's values, the
  same from the file, the folder and the folder written again (its files are named at random)."""
  from satjax import static_config
  from satjax.models import convert
  checkpoint_file = pi3_fixtures / "model.safetensors"
  pi3_config = convert.config_from_fixture_json(pi3_fixtures / "config.json")
  _, expected = convert.load_pi3(checkpoint_file, pi3_config)
  folder = tmp_path / "converted"
  convert.save_converted(str(folder), pi3_config, expected)
  loaded, load_base = [], convert.load_base
  monkeypatch.setattr(convert, "load_base", lambda *a: loaded.append(load_base(*a)) or loaded[-1])
  digests = []
  for base in (checkpoint_file, folder):
    config = smoke(**{"init.pi3_checkpoint": str(base), "mesh_shape": (4, 2)})
    config.model.pi3 = static_config.to_config(pi3_config)
    setup = trainer.make_setup(config, 4)
    trainable, frozen = trainer.init_params(setup, config)
    ground, clone = optim.merge(trainable, frozen)["ground"], trainable["satellite"]
    targets = setup.param_shapes["ground"]
    for got, want, target in zip(*map(jax.tree.leaves, (ground, expected, targets))):
      assert got.sharding == target.sharding, base
      np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    jax.tree.map(np.testing.assert_array_equal, clone,  # the trainable clone starts equal
                 pi3_lib.trunk_params(ground))
    assert all(a.is_deleted() for a in jax.tree.leaves(loaded.pop()))
    digests.append(checkpoint.fingerprint(trainer.load_base(setup, config)))
  convert.save_converted(str(folder), pi3_config, expected, overwrite=True)  # other file names
  digests.append(checkpoint.fingerprint(trainer.load_base(setup, config)))
  assert len(set(digests)) == 1, digests
  leaves, tree = jax.tree.flatten(expected)
  leaves[-1] = np.asarray(leaves[-1]).copy()
  leaves[-1].reshape(-1)[-1] = np.nextafter(leaves[-1].reshape(-1)[-1], np.inf)  # one ulp
  assert checkpoint.fingerprint(jax.tree.unflatten(tree, leaves)) != digests[0]


def test_a_base_of_other_dims_is_refused_naming_them(pi3_fixtures, tmp_path):
  config = smoke(**{"init.pi3_checkpoint": str(pi3_fixtures / "model.safetensors")})
  setup = trainer.make_setup(config, 4)  # the smoke Pi3 is not the fixture's
  with pytest.raises(ValueError, match="(?s)model.safetensors does not match the Pi3 config.*"
                     "Its shapes look like.*Set config.model.pi3 to the checkpoint's dims"):
    trainer.init_params(setup, config)
  with pytest.raises(ValueError, match="does not match the Pi3 config"):
    trainer.train_and_evaluate(config, str(tmp_path))
  assert not (tmp_path / "checkpoints").exists()  # no empty run left to resume from


@pytest.mark.parametrize("flag, says", [
    ("--config.data.imag_size=(1,2)", "--config.data.imag_size: no such config field 'imag_size'; "
                                      "Did you mean \"image_size\""),
    ("--config.optim.groups.metrc.learning_rate=1", "--config.optim.groups.metrc.learning_rate: "
                                                    "no such config field 'metrc'"),
    (f"--config={SMOKE[:-6]}:smok", "smok: ValueError: unknown config argument 'smok': variant "
                                    "is one of metric, base; the bare words are smoke"),
    ("--config=configs/nope.py", "--config: no such file 'configs/nope.py'"),
    ("--config=configs/nope.py --config.total_steps=3", "--config: no such file 'configs/nope.py'"),
    ("--config.total_steps=abc", "flag --config.total_steps=abc: invalid literal for int()"),
    ("--config.data.image_size.x=1 --config.total_steps=3",
     "one of --config.data.image_size.x, --config.total_steps: tuple indices must be"),
    ("stray", "unexpected arguments ['stray']: give every value with its own flag")],
    ids=["typo", "typo_in_a_group", "config_argument", "no_file", "no_file_and_an_override",
         "bad_value", "not_a_field", "positional"])
def test_a_bad_config_flag_is_said_in_one_line(flag, says):
  from absl import flags
  from ml_collections import config_flags
  from satjax import cli
  argv = ["train.py", f"--config={SMOKE}", *flag.split()]
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True,
                                  sys_argv=argv)
  with pytest.raises(SystemExit) as exit_:
    cli.parse_flags(argv, values)
  assert str(exit_.value).startswith("train.py: ") and says in str(exit_.value), exit_.value
  assert "Traceback" not in str(exit_.value)


def test_an_empty_folder_flag_is_refused():
  # `--workdir=$RUN` with RUN unset trained into the current folder (the repo), silently.
  from absl import flags
  from ml_collections import config_flags
  from satjax import cli, sweep
  for name in ("workdir", "out"):
    argv = ["train.py", f"--config={SMOKE}", f"--{name}="]
    values = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True,
                                    sys_argv=argv)
    flags.DEFINE_string(name, None, "", flag_values=values)
    with pytest.raises(SystemExit, match=rf"^train.py: --{name} is empty \(an unset shell "
                                         r"variable\?\): name a folder$"):
      cli.parse_flags(argv, values)
  with pytest.raises(ValueError, match=r"^--workdir is empty \(an unset shell variable\?\)"):
    sweep.build_runs([dict(name="a", config=SMOKE)], "")


def test_a_dict_field_given_one_value_says_how_to_give_it():
  # --config.eval.baselines=x.npz said only that 'x.npz' does not parse as a ConfigDict.
  from absl import flags
  from ml_collections import config_flags
  from satjax import cli
  argv = ["eval.py", f"--config={SMOKE}", "--config.eval.baselines=/data/pi3.npz"]
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True,
                                  sys_argv=argv)
  with pytest.raises(SystemExit, match=r"^eval.py: flag --config.eval.baselines=/data/pi3.npz: "
                                       r"Failed to parse .* as a ConfigDict: .*; that field is a "
                                       r"dict: give it whole, as --config.a.b=\"{'key': value}\""):
    cli.parse_flags(argv, values)


def test_an_override_given_twice_takes_its_last_value():
  # ml_collections alone joins a tuple field's two values, (1, 1, 1, 2), and refuses a parent
  # after its child; any other absl flag takes its last value, and so does every override.
  from absl import flags
  from ml_collections import config_flags
  from satjax import cli
  from configs import synthetic
  group = {**synthetic.get_config("smoke").optim.groups.metric.to_dict(), "learning_rate": 2e-3}
  argv = ["train.py", f"--config={SMOKE}", "--config.mesh_shape", "(1,1)", "--config.seed=1",
          "--config.optim.groups.metric.learning_rate=1.0", "--config.mesh_shape=(1,2)",
          f"--config.optim.groups.metric={group!r}", "--config.seed", "5"]
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True,
                                  sys_argv=argv)
  cli.parse_flags(argv, values)
  assert values.config.mesh_shape == (1, 2) and values.config.seed == 5
  assert values.config.optim.groups.metric.to_dict() == group
  assert argv == ["train.py", f"--config={SMOKE}", "--config.mesh_shape=(1,2)",
                  f"--config.optim.groups.metric={group!r}", "--config.seed=5"]
