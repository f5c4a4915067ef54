"""Sweeps: several training runs from one file, what `python -m satjax.sweep` runs.

  python -m satjax.sweep --sweep=configs/sweeps/ablation.py[:ARG] --workdir=DIR [--print_commands]
      [-- --config.total_steps=500 ...]

A sweep file defines `get_sweep(arg=None) -> list[dict]`, one dict per run:
  name       its folder under DIR (letters, digits, '.', '_', '-')
  config     the config file and its argument, as --config takes them: "configs/synthetic.py:smoke"
  overrides  optional {dotted key: value}, each becoming --config.KEY=VALUE: a str as typed on a
             command line, any other value as its repr (so tuples stay tuples)
Flags after `--` are added to every run's command line, and the last value of a key wins: a flag
that a later one sets again, or sets a parent of, is left out, so each key is set once (a tuple is
one value, --config.mesh_shape='(1, 1)', not a flag per item).

Every run is a `python train.py` command line, and the sweep builds every run's config from it with
train.py's own parser (config file, overrides, lock) before the first run starts, so a typo in any
run fails at once, and a command printed for a cluster makes the config the sweep would have run.
Runs trained here also pass, before the first starts, every check train.py makes before it trains
(`trainer.preflight`: data and base paths, step intervals, the batch over this machine's devices),
so a bad last run does not wait for the others to finish.

Default: the runs in turn (train, then the evaluation that train_and_evaluate ends with) into
DIR/<name>; a run whose workdir holds its final checkpoint and every protocol's results is skipped,
so a resumed sweep redoes nothing (checkpoints of another config are refused, as train.py
refuses them). Then DIR/summary.md and summary.json compare the runs: one table
per protocol and eval source, a row per run, its headline row (HEADLINE_ROWS).
--print_commands: prints each run's train.py command line (shell-quoted) and runs nothing.
"""

import dataclasses
import importlib.machinery
import importlib.util
import json
import os
import re
import shlex
import sys
import traceback
from typing import Any

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from satjax import checkpoint, cli, evaluate, trainer, writer
from satjax.data import sources as data_sources

RUN_KEYS = ("name", "config", "overrides")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
SUMMARY_FILES = ("summary.json", "summary.md")  # what the sweep writes beside the runs' folders
# A run's own model is its "Ours" row; without a satellite, localisation has only the regression C.
HEADLINE_ROWS = ("Ours", "Ours (regression C)")
# What train.py says in one line (a config that cannot run, data that ran out, a non-finite loss,
# a step folder that holds no checkpoint), said for the run it is about.
USER_ERRORS = (trainer.ConfigError, trainer.DataExhaustedError, FloatingPointError,
               checkpoint.IncompleteCheckpointError)


@dataclasses.dataclass(frozen=True)
class Run:
  name: str
  argv: tuple[str, ...]                # train.py's flags: --config=, --workdir=, --config.KEY=...
  config: ml_collections.ConfigDict    # what train.py builds from argv, locked
  workdir: str

  @property
  def command(self) -> str:
    return shlex.join(("python", "train.py") + self.argv)


# --------------------------------------------------------------------------------------------------
# Building the runs


def load_sweep(spec: str) -> list[dict[str, Any]]:
  """The runs of a sweep file `path[:arg]`: its get_sweep(arg), each checked for its keys. The
  file's own error (a syntax error, an import that fails, get_sweep raising) is a ValueError
  naming the file and its line."""
  path, _, arg = spec.partition(":")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"sweep file {path!r} not found")
  # Of any name, as --config reads its file (spec_from_file_location takes only *.py).
  loader = importlib.machinery.SourceFileLoader("satjax_sweep_file", path)
  module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name, loader))
  try:
    loader.exec_module(module)
  except Exception as e:
    raise ValueError(f"sweep file {_file_error(path, e)}") from e
  if not callable(getattr(module, "get_sweep", None)):
    raise AttributeError(f"sweep file {path} defines no get_sweep(arg=None)")
  try:
    runs = module.get_sweep(arg or None)
  except Exception as e:
    raise ValueError(f"sweep file {_file_error(path, e)} (in get_sweep({arg or None!r}))") from e
  if not runs:
    raise ValueError(f"{path}: get_sweep({arg!r}) returned no runs")
  if not isinstance(runs, (list, tuple)):
    raise ValueError(f"{path}: get_sweep({arg or None!r}) returned a {type(runs).__name__}, not "
                     "a list of runs, each a dict")
  names = set()
  for i, run in enumerate(runs):
    unknown = set(run) - set(RUN_KEYS) if isinstance(run, dict) else set()
    if (not isinstance(run, dict) or unknown or not isinstance(run.get("name"), str)
        or not isinstance(run.get("config"), str)
        or not isinstance(run.get("overrides") or {}, dict)):
      raise ValueError(f"{path}: run {i} is {run!r}; a run is a dict with 'name' and 'config' "
                       "(strings) and optionally 'overrides' (a dict)"
                       + (f"; unknown: {sorted(unknown)}" if unknown else ""))
    if not NAME.fullmatch(run["name"]) or run["name"] in names | set(SUMMARY_FILES):
      raise ValueError(f"{path}: run {i} has the name {run['name']!r}; names are unique folder "
                       f"names of letters, digits, '.', '_' and '-', and not {SUMMARY_FILES}")
    names.add(run["name"])
  return runs


def _file_error(path: str, error: Exception) -> str:
  """'path, line N: Error: text' of an error raised by (or, a syntax error, in) the file path."""
  if isinstance(error, SyntaxError):  # no line for a file of null bytes (not Python at all)
    return f"{path}{f', line {error.lineno}' if error.lineno else ''}: SyntaxError: {error.msg}"
  lines = [frame.lineno for frame in traceback.extract_tb(error.__traceback__)
           if os.path.abspath(frame.filename) == os.path.abspath(path)]
  where = f", line {lines[-1]}" if lines else ""
  return f"{path}{where}: {type(error).__name__}: {error}"


def override_flag(key: str, value: Any) -> str:
  return f"--config.{key}={value if isinstance(value, str) else repr(value)}"


def parse_train_flags(argv: list[str]) -> tuple[ml_collections.ConfigDict, str]:
  """(config, workdir) as train.py parses its flags `argv` (without the program name)."""
  argv = ["train.py", *argv]
  values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "the training config file", flag_values=values,
                                  lock_config=True, sys_argv=argv)
  flags.DEFINE_string("workdir", None, "where checkpoints, logs and results go",
                      flag_values=values)
  values(argv)
  return values.config, values.workdir


def build_runs(entries: list[dict[str, Any]], workdir: str, extra_flags: tuple[str, ...] = (),
               check_paths: bool = True) -> list[Run]:
  """Every run's command line and config; the first bad one raises, naming its run.
  check_paths: the runs train here: their data and checkpoints must exist, and their configs pass
  `trainer.preflight` (not for commands run elsewhere)."""
  if not workdir:  # os.path.join("", name): every run would land in the current folder
    raise ValueError("--workdir is empty (an unset shell variable?): name the sweep's folder")
  bad = [f for f in extra_flags if not f.startswith("--config.")]
  if bad:
    raise ValueError(f"flags for every run must be --config.KEY=VALUE overrides, got {bad}")
  runs = []
  for entry in entries:
    name, run_dir = entry["name"], os.path.join(workdir, entry["name"])
    overrides = [override_flag(k, v) for k, v in (entry.get("overrides") or {}).items()]
    argv = (f"--config={entry['config']}", f"--workdir={run_dir}",
            *cli.last_wins([*overrides, *extra_flags]))
    try:
      config_file = entry["config"].partition(":")[0]
      if not os.path.isfile(config_file):
        raise FileNotFoundError(f"config file {config_file!r} not found")
      config, _ = parse_train_flags(list(argv))
      if not isinstance(config, ml_collections.ConfigDict):
        raise TypeError(f"{config_file}: get_config() returned {type(config).__name__}, "
                        "not a ConfigDict")
      check_config(config)
      if check_paths:  # then every check train.py makes before it trains: on this machine's mesh
        data_sources.check_paths(config)
        trainer.preflight(config)
    except Exception as e:  # the message names the run; the cause stays chained
      raise ValueError(f"sweep run {name!r} ({shlex.join(argv)}):\n{cli.error_text(e)}") from e
    runs.append(Run(name, argv, config, run_dir))
  return runs


def check_config(config: ml_collections.ConfigDict) -> None:
  """What the trainer checks before training: the task, model, objective and protocols."""
  trainer.make_task(config)


# --------------------------------------------------------------------------------------------------
# Finished runs and their results


def protocols_run(config: ml_collections.ConfigDict) -> tuple[str, ...]:
  """The protocols train_and_evaluate evaluates at its end (the metric task only)."""
  return tuple(config.eval.protocols) if config.task == "metric" else ()


def read_results(run: Run) -> dict[str, dict[str, Any]] | None:
  """{protocol: {"step": ..., "results": {source: {row: {metric: value}}}}} from DIR/<name>/eval,
  or None where a protocol has none yet."""
  out = {}
  for protocol in protocols_run(run.config):
    path = os.path.join(run.workdir, "eval", f"{protocol}.json")
    if not os.path.exists(path):
      return None
    with open(path) as f:
      out[protocol] = json.load(f)
  return out


def is_finished(run: Run) -> bool:
  """The final checkpoint exists, and so do the run's results: every protocol's of that step (an
  evaluation every eval_every_steps writes the same files earlier), a base run's exported Pi3.
  Checkpoints of another config raise trainer.RunMismatchError (train.py would refuse them too)."""
  directory = os.path.join(run.workdir, "checkpoints")
  if not os.path.isdir(directory):
    return False
  # Read-only: a writable one would start deleting a torn save's folder in the background,
  # racing the cleanup of the training run that follows it.
  ckpt = checkpoint.Checkpointer(directory, read_only=True)
  try:
    step = ckpt.latest_step()
    saved = None if step is None else ckpt.meta(step)  # IncompleteCheckpointError: a bare folder
  finally:
    ckpt.close()
  if saved is not None:
    trainer.check_trained_with(run.config, saved, directory, step)
  final = trainer.final_step(run.config)
  results = read_results(run)
  # Orbax names the params folder only once it is whole: an export cut short has none.
  exported = run.config.task != "base" or os.path.isdir(os.path.join(run.workdir, "pi3", "params"))
  return step is not None and step >= final and exported and results is not None and all(
      r["step"] == step for r in results.values())


# --------------------------------------------------------------------------------------------------
# The summary


def headline(rows: dict[str, dict[str, float]]) -> dict[str, Any] | None:
  """A run's own model in one table: {"row": its name, **its values, "scale_error" where the
  protocol has one}, or None where the table has no such row."""
  row = next((r for r in HEADLINE_ROWS if r in rows), None)
  if row is None:
    return None
  scale = rows.get("scale error", {}).get("Ours")
  return {"row": row, **rows[row], **({} if scale is None else {"scale_error": scale})}


def summarize(runs: list[Run], sweep: str, workdir: str) -> tuple[dict[str, Any], str]:
  """Writes DIR/summary.json and summary.md; returns both.

  summary.json: {"sweep", "runs": {name: {command, workdir, step, results: {protocol: {source:
  {row: {metric: value}}}}}}, "headline": {protocol: {source: {name: headline(...)}}}}.
  """
  summary = {"sweep": sweep, "runs": {}, "headline": {}}
  for run in runs:
    results = read_results(run) or {}
    summary["runs"][run.name] = {
        "command": run.command, "workdir": run.workdir,
        "step": next((r["step"] for r in results.values()), None),
        "results": {p: r["results"] for p, r in results.items()}}
    for protocol, r in results.items():
      for source, rows in r["results"].items():
        if (own := headline(rows)) is not None:
          summary["headline"].setdefault(protocol, {}).setdefault(source, {})[run.name] = own
  markdown = summary_markdown(summary, runs)
  os.makedirs(workdir, exist_ok=True)
  writer.write_whole(os.path.join(workdir, SUMMARY_FILES[0]), json.dumps(summary, indent=2))
  writer.write_whole(os.path.join(workdir, SUMMARY_FILES[1]), markdown)
  return summary, markdown


def summary_markdown(summary: dict[str, Any], runs: list[Run]) -> str:
  """The runs and their flags, then per protocol and eval source one table, a row per run (named
  with its row where that is not "Ours"), in satjax.evaluate's layout."""
  lines = [f"# Sweep {summary['sweep']}", "", "| run | step | train.py flags |", "|---|---|---|"]
  for run in runs:
    flags_shown = " ".join(a for a in run.argv if not a.startswith("--workdir="))
    lines.append(f"| {run.name} | {summary['runs'][run.name]['step']} | `{flags_shown}` |")
  lines += ["", "Each table below: a row per run, its own model (the protocol's \"Ours\" row).", ""]
  for protocol, by_source in summary["headline"].items():
    tables = {}
    for source, by_run in by_source.items():
      rows = {name if own["row"] == "Ours" else f"{name}: {own['row']}": own
              for name, own in by_run.items()}
      scale = {name: own["scale_error"] for name, own in by_run.items() if "scale_error" in own}
      tables[source] = {**rows, **({"scale error": scale} if scale else {})}
    lines.append(evaluate.markdown_table(protocol, tables))
  return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Running


def run_sweep(sweep: str, workdir: str, extra_flags: tuple[str, ...] = (),
              print_commands: bool = False) -> list[Run]:
  """Builds every run, then prints their commands or runs the unfinished ones and summarizes."""
  runs = build_runs(load_sweep(sweep), workdir, tuple(extra_flags), check_paths=not print_commands)
  return run_built(runs, sweep, workdir, print_commands)


def run_built(runs: list[Run], sweep: str, workdir: str, print_commands: bool = False
              ) -> list[Run]:
  """`run_sweep` once its runs are built."""
  if print_commands:
    for run in runs:
      print(run.command)
    return runs
  for i, run in enumerate(runs):
    try:
      if is_finished(run):
        logging.info("sweep run %d/%d %s: finished before, skipped", i + 1, len(runs), run.name)
        continue
      logging.info("sweep run %d/%d %s: %s", i + 1, len(runs), run.name, run.command)
      trainer.train_and_evaluate(run.config, run.workdir)
    except USER_ERRORS as e:
      raise type(e)(f"sweep run {run.name!r}: {e}") from e  # what train.py says in one line
  print(summarize(runs, sweep, workdir)[1])
  return runs


def main(argv: list[str]) -> None:
  logging.set_verbosity(logging.INFO)
  trainer.quiet_library_logs()
  try:  # a bad sweep file or run is the user's to mend: said in one line, before any run starts
    runs = build_runs(load_sweep(FLAGS.sweep), FLAGS.workdir, tuple(argv[1:]),
                      check_paths=not FLAGS.print_commands)
  except (AttributeError, FileNotFoundError, ValueError) as e:
    sys.exit(f"satjax.sweep: {e}")
  if os.path.isfile(FLAGS.workdir):
    sys.exit(f"satjax.sweep: --workdir={FLAGS.workdir} is a file, not a folder")
  try:
    run_built(runs, FLAGS.sweep, FLAGS.workdir, FLAGS.print_commands)
  except USER_ERRORS as e:
    sys.exit(f"satjax.sweep: {e}")  # the runs before it keep what they wrote


if __name__ == "__main__":
  flags.DEFINE_string("sweep", None, "the sweep file, path[:arg]")
  flags.DEFINE_string("workdir", None, "the sweep's folder: a workdir per run, the summary")
  flags.DEFINE_bool("print_commands", False, "print every run's train.py command and run nothing")
  flags.mark_flags_as_required(["sweep", "workdir"])
  FLAGS = flags.FLAGS
  app.run(main)
