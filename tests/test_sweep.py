"""satjax.sweep: every run's config fails early, printed commands rebuild the same configs, and a
tiny real sweep trains, summarizes and, run again, redoes nothing.

The real sweep trains two runs of the synthetic smoke config, two steps of stage 1 each, of two
seeds: one model, so the second run compiles nothing the first did not.
"""

import json
import os
import pathlib
import re
import shlex
import subprocess
import sys

import pytest
from absl import flags
from ml_collections import config_flags

from conftest import fill_the_disk, tensorboard_scalars
from satjax import sweep, trainer, writer

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def in_repo(monkeypatch):
  monkeypatch.chdir(REPO)  # config paths are relative to the repo, as for train.py


def write_sweep(path, runs) -> str:
  path.write_text(f"def get_sweep(arg=None):\n  return {runs!r}\n")
  return str(path)


ONE = {"mesh_shape": (1, 1)}  # a mesh of one device: the smoke batch of 2 on any machine


def no_training(monkeypatch):
  """Records the runs train_and_evaluate is called for, training none."""
  calls = []
  monkeypatch.setattr(trainer, "train_and_evaluate", lambda config, workdir: calls.append(workdir))
  return calls


@pytest.mark.parametrize("third, error", [
    (dict(config="configs/synthetic.py:smoke", overrides={"totl_steps": 5}),
     r"sweep run 'third'.*\n.*'totl_steps'\nDid you mean \"total_steps\""),
    (dict(config="configs/synthetic.py:smoke", overrides={"eval.protocols": ("localisation",)}),
     r"sweep run 'third'.*\nconfig.eval.protocols: unknown \['localisation'\]"),
    (dict(config="configs/synthetic.py:smoke,ablation=nosatt"),
     r"sweep run 'third'.*\n(.*\n)*.*unknown ablation 'nosatt'"),
    (dict(config="configs/synthetic.py:smoke", overrides={"init.pi3_checkpoint": "nowhere"}),
     r"sweep run 'third'.*\nconfig.init.pi3_checkpoint = 'nowhere' does not exist"),
    # what train.py refuses before it trains (trainer.preflight), refused before the first run
    (dict(config="configs/synthetic.py:smoke", overrides={"checkpoint.every_steps": 0, **ONE}),
     r"sweep run 'third'.*\nconfig.checkpoint.every_steps must be >= 1, got 0"),
    (dict(config="configs/synthetic.py:smoke"),  # this suite's 8 devices do not divide 2 samples
     r"sweep run 'third'.*\nconfig.data.batch_size \(2\) must be divisible by the 8 devices"),
])
def test_a_bad_third_run_fails_before_the_first_trains(tmp_path, monkeypatch, third, error):
  calls = no_training(monkeypatch)
  spec = write_sweep(tmp_path / "sweep.py", [
      dict(name="first", config="configs/synthetic.py:smoke", overrides=ONE),
      dict(name="second", config="configs/synthetic.py:smoke,ablation=nocorrection",
           overrides=ONE),
      dict(name="third", **third)])
  with pytest.raises(ValueError, match=error):
    sweep.run_sweep(spec, str(tmp_path / "runs"))
  assert calls == [] and not (tmp_path / "runs").exists()


def test_sweep_files_are_checked(tmp_path):
  with pytest.raises(ValueError, match="run 1 has the name 'a'; names are unique"):
    sweep.load_sweep(write_sweep(tmp_path / "s.py", [dict(name="a", config="c"),
                                                      dict(name="a", config="c")]))
  with pytest.raises(ValueError, match=r"run 0 is .*unknown: \['override'\]"):
    sweep.load_sweep(write_sweep(tmp_path / "s.py", [dict(name="a", config="c", override={})]))
  with pytest.raises(ValueError, match="run 0 has the name '../up'"):
    sweep.load_sweep(write_sweep(tmp_path / "s.py", [dict(name="../up", config="c")]))
  with pytest.raises(ValueError, match=r"run 0 has the name 'summary.md'; .* not \('summary"):
    sweep.load_sweep(write_sweep(tmp_path / "s.py", [dict(name="summary.md", config="c")]))
  # The file's own errors name it and the line (they were tracebacks), and runs of other types.
  bad = tmp_path / "bad.py"
  for text, says in (("def get_sweep(arg=None)\n  return []\n", r"bad.py, line 1: SyntaxError"),
                     ("\nimport no_such_module_here\n", r"bad.py, line 2: ModuleNotFoundError"),
                     ("def get_sweep(arg=None):\n  return 1 / 0\n",
                      r"bad.py, line 2: ZeroDivisionError: .* \(in get_sweep\(None\)\)"),
                     ("def get_sweep(arg=None):\n  return dict(name='a', config='c')\n",
                      r"returned a dict, not a list of runs"),
                     ("def get_sweep(arg=None):\n  return [dict(name=3, config='c')]\n",
                      r"run 0 is .*'name' and 'config' \(strings\)"),
                     ("def get_sweep(arg=None):\n  return [dict(name='a', config='c', "
                      "overrides=['seed'])]\n", r"run 0 is .*'overrides' \(a dict\)$")):
    bad.write_text(text)
    with pytest.raises(ValueError, match=says):
      sweep.load_sweep(str(bad))
  (tmp_path / "sweep.txt").write_text("def get_sweep(arg=None):\n  return [dict(name='a', "
                                      "config='c')]\n")  # a file of any name, as --config reads
  assert sweep.load_sweep(str(tmp_path / "sweep.txt")) == [dict(name="a", config="c")]


def parse_like_train_py(argv):
  """(config, workdir) from a train.py command line, parsed as train.py defines its flags."""
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True,
                                  sys_argv=argv)
  flags.DEFINE_string("workdir", None, "", flag_values=values)
  values(argv)
  return values.config, values.workdir


def test_overrides_of_every_type_survive_the_command_line():
  overrides = {"seed": 3, "eval.result_line": False, "optim.groups.metric.learning_rate": 3e-4,
               "data.meters_per_pixel": 2, "data.image_size": (28, 56), "init.pi3_checkpoint": "",
               "eval.protocols": ("localization",), "eval.baselines": {"m": "a b.npz"}}
  run, = sweep.build_runs([dict(name="a", config="configs/synthetic.py:smoke",
                                overrides=overrides)], "out", check_paths=False)
  config, _ = parse_like_train_py(shlex.split(run.command)[1:])
  assert config.to_dict() == run.config.to_dict()
  for key, value in overrides.items():
    node = config
    for name in key.split("."):
      node = node[name]
    assert (node.to_dict() if hasattr(node, "to_dict") else node) == value, key
  assert type(config.data.meters_per_pixel) is float  # parsed by the field's type
  assert config.objective.meters_per_pixel == 2.0  # a FieldReference follows its source


def test_the_last_flag_of_a_key_wins_and_each_key_is_set_once():
  # Given twice, ml_collections joins a tuple field's values, ('localization', 'mono_depth'), and
  # refuses a parent after its child; the sweep drops a flag that a later one replaces.
  from configs import synthetic
  group = {**synthetic.get_config("smoke").optim.groups.metric.to_dict(), "learning_rate": 2e-3}
  overrides = {"eval.protocols": ("localization",), "mesh_shape": (1, 1), "seed": 3,
               "optim.groups.metric.learning_rate": 3e-4}
  extra = ("--config.eval.protocols=('mono_depth',)", "--config.mesh_shape=(1,1)",
           "--config.total_steps=5", "--config.total_steps=7",
           f"--config.optim.groups.metric={group!r}")
  run, = sweep.build_runs([dict(name="a", config="configs/synthetic.py:smoke",
                                overrides=overrides)], "out", extra, check_paths=False)
  for config in (run.config, parse_like_train_py(shlex.split(run.command)[1:])[0]):
    assert config.eval.protocols == ("mono_depth",) and config.mesh_shape == (1, 1)
    assert config.total_steps == 7 and config.seed == 3
    assert config.optim.groups.metric.to_dict() == group
  keys = [a.partition("=")[0] for a in run.argv]
  assert len(keys) == len(set(keys)), run.argv
  assert run.argv[2:] == ("--config.seed=3", *extra[:2], *extra[3:])


def test_a_bad_sweep_file_or_run_is_said_in_one_line(tmp_path):
  (tmp_path / "typo.py").write_text("def get_sweep(arg=None)\n  return []\n")
  for sweep, says in (("configs/sweeps/ablaton.py", "sweep file 'configs/sweeps/ablaton.py' not "
                       "found"),
                      ("configs/sweeps/ablation.py:configs/synthetic.py:smok",
                       "unknown config argument 'smok'"),
                      (str(tmp_path / "typo.py"), "typo.py, line 1: SyntaxError: expected ':'")):
    out = subprocess.run([sys.executable, "-m", "satjax.sweep", f"--sweep={sweep}",
                          f"--workdir={tmp_path}", "--print_commands"], cwd=REPO,
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert out.stderr.startswith("satjax.sweep: ") and says in out.stderr, out.stderr[-3000:]
  # What train.py refuses in one line (trainer.ConfigError), said for the run it is about.
  spec = write_sweep(tmp_path / "sweep.py", [dict(name="a", config="configs/synthetic.py:smoke",
                                                  overrides={"log_every_steps": 0})])
  out = subprocess.run([sys.executable, "-m", "satjax.sweep", f"--sweep={spec}",
                        f"--workdir={tmp_path / 'runs'}"], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
  assert out.stderr.startswith("satjax.sweep: sweep run 'a' (--config="), out.stderr
  assert out.stderr.strip().splitlines()[-1] == "config.log_every_steps must be >= 1, got 0"
  # A run's step folder that holds no checkpoint (train.py says to delete it): the same.
  spec = write_sweep(tmp_path / "sweep.py", [dict(name="a", config="configs/synthetic.py:smoke",
                                                  overrides=ONE)])
  (tmp_path / "runs" / "a" / "checkpoints" / "9").mkdir(parents=True)
  out = subprocess.run([sys.executable, "-m", "satjax.sweep", f"--sweep={spec}",
                        f"--workdir={tmp_path / 'runs'}"], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
  assert re.search(r"satjax.sweep: sweep run 'a': \S+/checkpoints/9 is not a complete checkpoint",
                   out.stderr), out.stderr[-3000:]


def test_printed_commands_parse_back_to_the_sweeps_configs(tmp_path):
  from configs import synthetic
  workdir = tmp_path / "a sweep"  # a space: the commands must quote
  out = subprocess.run(
      [sys.executable, "-m", "satjax.sweep", "--sweep=configs/sweeps/ablation.py",
       f"--workdir={workdir}", "--print_commands", "--", "--config.total_steps=500",
       "--config.eval.protocols=('localization', 'ablation')"],
      cwd=REPO, capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
  lines = out.stdout.strip().splitlines()
  assert len(lines) == 3, out.stdout
  for line, (name, arg) in zip(lines, [("full", None), ("nosat", "ablation=nosat"),
                                       ("nocorrection", "ablation=nocorrection")]):
    argv = shlex.split(line)
    assert argv[:2] == ["python", "train.py"]
    config, run_dir = parse_like_train_py(argv[1:])
    expected = synthetic.get_config(arg)
    expected.total_steps = 500
    expected.eval.protocols = ("localization", "ablation")
    assert config.to_dict() == expected.to_dict(), name
    assert run_dir == str(workdir / name)
  assert lines[1].count("ablation=nosat") == 1 and "nosat" not in lines[0]
  assert not workdir.exists()  # printing runs nothing


def test_the_ablation_sweep_takes_another_base_config():
  runs = sweep.build_runs(sweep.load_sweep("configs/sweeps/ablation.py:config=configs/nuscenes.py"
                                           ":variant=tiny"), "out", check_paths=False)
  assert [r.name for r in runs] == ["full", "nosat", "nocorrection"]
  assert [r.config.model.use_satellite for r in runs] == [True, False, True]
  assert [r.config.model.use_correction for r in runs] == [True, True, False]
  assert all(r.config.data.image_size == (56, 98) for r in runs)  # nuScenes' tiny variant


def test_a_tiny_sweep_trains_summarizes_and_resumes_without_redoing(tmp_path, monkeypatch):
  train = trainer.train_and_evaluate
  common = {"eval.protocols": ("localization",), "mesh_shape": (1, 1), "total_steps": 2}
  spec = write_sweep(tmp_path / "sweep.py", [
      dict(name="a", config="configs/synthetic.py:smoke", overrides=common),
      dict(name="b", config="configs/synthetic.py:smoke", overrides={**common, "seed": 1})])
  workdir = tmp_path / "runs"
  sweep.run_sweep(spec, str(workdir))

  summary = json.loads((workdir / "summary.json").read_text())
  table = summary["headline"]["localization"]["test_cross_area"]
  assert list(table) == ["a", "b"]
  for name in "ab":
    own = json.loads((workdir / name / "eval" / "localization.json").read_text())
    assert own["step"] == summary["runs"][name]["step"] == 2
    assert table[name] == {"row": "Ours", **own["results"]["test_cross_area"]["Ours"]}
  assert table["a"]["position_mean"] != table["b"]["position_mean"]  # two seeds, two models
  markdown = (workdir / "summary.md").read_text()
  rows = [line for line in markdown.splitlines() if line.startswith(("| a |", "| b |"))]
  assert len(rows) == 4  # the run list and the localisation table
  assert f"{table['b']['position_mean']:.4f}" in rows[-1]

  calls = no_training(monkeypatch)
  sweep.run_sweep(spec, str(workdir))
  assert calls == []  # both finished: nothing trains or evaluates again
  assert (workdir / "summary.md").read_text() == markdown
  # A disk that fills while the summaries are written keeps the last whole ones.
  before = {name: (workdir / name).read_text() for name in sweep.SUMMARY_FILES}
  with pytest.MonkeyPatch.context() as mp:
    fill_the_disk(mp, writer)
    with pytest.raises(OSError, match="No space left"):
      sweep.summarize(sweep.build_runs(sweep.load_sweep(spec), str(workdir))[:1], "b", str(workdir))
  assert {name: (workdir / name).read_text() for name in sweep.SUMMARY_FILES} == before
  assert not list(workdir.glob("*.partial"))
  # The same folders under another config are not finished runs of it, as train.py would say.
  for flag, error in [("--config.optim.groups.metric.learning_rate=0.5",
                       r"config.optim.groups.metric.learning_rate = .* there, 0.5 now"),
                      ("--config.total_steps=1", r"trained for total_steps=2 .* resolves to 1")]:
    with pytest.raises(trainer.RunMismatchError, match=rf"sweep run 'a': .*{error}"):
      sweep.run_sweep(spec, str(workdir), (flag,))
  assert calls == [] and (workdir / "summary.md").read_text() == markdown

  (workdir / "b" / "eval" / "localization.json").unlink()  # b lost its results: b alone reruns
  sweep.run_sweep(spec, str(workdir))
  assert calls == [str(workdir / "b")]

  # A finished run trained again by hand (train.py on its folder): no step is compiled or run,
  # its final evaluation runs once more, and the logs keep one row of it, not two.
  monkeypatch.setattr(trainer, "train_and_evaluate", train)
  monkeypatch.setattr(trainer, "jit_train_step", None)
  a = workdir / "a"
  files = ("metrics.jsonl", "eval_metrics.jsonl", "eval/localization.json")
  before = {name: (a / name).read_text() for name in files}
  (a / "eval" / "localization.json").unlink()
  run_a = sweep.build_runs(sweep.load_sweep(spec), str(workdir))[0]
  train(run_a.config, run_a.workdir)
  assert {name: (a / name).read_text() for name in files} == before
  assert len(before["eval_metrics.jsonl"].splitlines()) == 1
  # TensorBoard, too, shows each number of step 2 once: the train row and the evaluation.
  shown = [(tag, step) for tag, step in tensorboard_scalars(a / "tensorboard") if step == 2]
  assert len(shown) == len(set(shown)) and ("loss", 2) in shown, shown
  assert any(tag.startswith("eval_metrics/localization/") for tag, _ in shown), shown
