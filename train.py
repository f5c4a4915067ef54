"""Trains a model: `python train.py --config=configs/<name>.py[:args] --workdir=DIR [--config.a.b=v]`.

Resumes from the latest checkpoint in the workdir. The config is locked, so a typo in an override
fails at once. On several hosts, pass --multihost (JAX finds the cluster: SLURM, TPU pods, ...) or the
coordinator's address, the process count and this process's id.
"""

import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from satjax import checkpoint, cli, hosts, trainer
from satjax.data import BadSampleError, pipeline, sources

config_flags.DEFINE_config_file("config", None, "the training config file", lock_config=True)
flags.DEFINE_string("workdir", None, "where checkpoints, logs and results go")
cli.define_process_flags()
flags.mark_flags_as_required(["config", "workdir"])
FLAGS = flags.FLAGS


def main(argv):
  del argv
  logging.set_verbosity(logging.INFO)
  trainer.use_compilation_cache()
  cli.join_processes("train.py")
  # What a user can mend, said in one line (exit 1), not a traceback.
  if os.path.exists(FLAGS.workdir) and not os.path.isdir(FLAGS.workdir):
    sys.exit(f"train.py: --workdir={FLAGS.workdir} is a file, not a folder")
  try:  # a config that trains something, its data and its base, before anything is built
    sources.check_trains(FLAGS.config)
    sources.check_paths(FLAGS.config)
  except (ValueError, FileNotFoundError) as e:
    sys.exit(f"train.py: {e}")
  try:
    with hosts.stop_others_on_failure():  # on several hosts: the others stop too, saying why
      trainer.train_and_evaluate(FLAGS.config, FLAGS.workdir)
  except (trainer.ConfigError, trainer.DataExhaustedError, BadSampleError,
          pipeline.NoGoodSampleError, FloatingPointError, checkpoint.IncompleteCheckpointError,
          hosts.FailedElsewhereError) as e:
    # A config that cannot run, data that ran out or cannot be read, a non-finite loss, another
    # host's failure at a point they all stop at.
    sys.exit(f"train.py: {e}")
  except KeyboardInterrupt:
    # XLA may be compiling on threads of its own: a normal interpreter exit tears them down
    # mid-work (a segfault). The step loop has already let a save in flight finish.
    print("train.py: interrupted; the same command resumes from the last checkpoint",
          file=sys.stderr, flush=True)
    hosts.exit_now(130)  # (on several hosts, the others stop too)


if __name__ == "__main__":
  app.run(main, flags_parser=cli.parse_flags)
