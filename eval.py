"""Evaluates a trained run: `python eval.py --config=configs/<name>.py --workdir=DIR
[--protocol=NAME ...] [--checkpoint_step=K]`.

Restores the trainable parameters of the latest (or the given) checkpoint and the frozen base the
config names, runs the protocols (default: the config's eval.protocols) on every eval source,
writes DIR/eval/<protocol>.json and .md and pictures, and prints the tables (and the RESULT line
when the config asks for it). docs/evaluation.md describes every number. On several hosts, run it on
each with --multihost or the coordinator's address, the process count and this process's id, as
train.py takes them.
"""

import os
import sys
import time

from absl import app, flags, logging
from ml_collections import config_flags

from satjax import checkpoint, cli, evaluate, hosts, sharding, trainer
from satjax.data import BadSampleError, sources

config_flags.DEFINE_config_file("config", None, "the run's config file", lock_config=True)
flags.DEFINE_string("workdir", None, "the run's workdir (checkpoints/ inside)")
flags.DEFINE_multi_string("protocol", None, f"protocols to run ({', '.join(evaluate.PROTOCOLS)})")
flags.DEFINE_integer("checkpoint_step", None, "the step to evaluate (default: the latest)")
cli.define_process_flags()
flags.mark_flags_as_required(["config", "workdir"])
FLAGS = flags.FLAGS


def main(argv):
  del argv
  start = time.perf_counter()
  logging.set_verbosity(logging.INFO)
  trainer.use_compilation_cache()
  trainer.quiet_library_logs()
  config = FLAGS.config
  protocols = tuple(FLAGS.protocol or config.eval.protocols)
  unknown = [p for p in protocols if p not in evaluate.PROTOCOLS]
  if unknown:
    sys.exit(f"eval.py: unknown --protocol {unknown}; known: {sorted(evaluate.PROTOCOLS)}")
  cli.join_processes("eval.py")
  try:
    mesh = sharding.make_mesh(tuple(config.mesh_shape))
    files = evaluate.check_config(config, protocols, mesh)  # the baselines' files: read once
  except ValueError as e:
    sys.exit(f"eval.py: {e}")
  # What restoring needs, checked first: a message and exit 1, not a traceback. Without opening
  # the checkpoints: Orbax would create a missing folder, and its clean-up thread, still running
  # at an early exit, prints one.
  folder = os.path.join(FLAGS.workdir, "checkpoints")
  if os.path.isfile(FLAGS.workdir):
    sys.exit(f"eval.py: --workdir={FLAGS.workdir} is a file, not a run's folder")
  if not os.path.isdir(folder):
    sys.exit(f"eval.py: {FLAGS.workdir} holds no run ({folder} does not exist): train first "
             "(python train.py --config=... --workdir=...)")
  steps = sorted(int(d) for d in os.listdir(folder) if d.isdigit())  # the committed steps
  if not steps:
    sys.exit(f"eval.py: no checkpoint under {folder}: train first")
  if FLAGS.checkpoint_step is not None and FLAGS.checkpoint_step not in steps:
    sys.exit(f"eval.py: no checkpoint of step {FLAGS.checkpoint_step} under {folder}; there are "
             f"{steps}")
  try:
    sources.check_paths(config, data=("eval_data",))  # the eval data and the frozen base
  except FileNotFoundError as e:
    sys.exit(f"eval.py: {e}")
  try:
    with hosts.stop_others_on_failure():  # on several hosts: the others stop too, saying why
      params, step, setup = trainer.restore_for_eval(config, FLAGS.workdir,
                                                     FLAGS.checkpoint_step)
      results = evaluate.evaluate(config, params, FLAGS.workdir, protocols, step, setup.mesh,
                                  files)
  except (trainer.RunMismatchError, checkpoint.IncompleteCheckpointError, BadSampleError,
          hosts.FailedElsewhereError) as e:  # (an evaluation reads every record: none skipped)
    sys.exit(f"eval.py: {e}")
  for name in protocols:
    print(evaluate.markdown_table(name, results[name]))
  if config.eval.result_line:
    print(evaluate.result_line(results, time.perf_counter() - start))


if __name__ == "__main__":
  app.run(main, flags_parser=cli.parse_flags)
