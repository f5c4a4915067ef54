"""Trains a model: `python train.py --config=configs/<name>.py[:args] --workdir=DIR [--config.a.b=v]`.

Resumes from the latest checkpoint in the workdir. The config is locked, so a typo in an override
fails at once. On several hosts, pass --multihost (JAX finds the cluster: SLURM, TPU pods, ...) or the
coordinator's address, the process count and this process's id.
"""

from absl import app, flags, logging
from ml_collections import config_flags

from satjax import trainer

config_flags.DEFINE_config_file("config", None, "the training config file", lock_config=True)
flags.DEFINE_string("workdir", None, "where checkpoints, logs and results go")
flags.DEFINE_bool("multihost", False, "join the other processes with jax.distributed.initialize()")
flags.DEFINE_string("coordinator_address", None, "host:port of process 0 (implies --multihost)")
flags.DEFINE_integer("num_processes", None, "number of processes (with --coordinator_address)")
flags.DEFINE_integer("process_id", None, "this process's id (with --coordinator_address)")
flags.mark_flags_as_required(["config", "workdir"])
FLAGS = flags.FLAGS


def main(argv):
  del argv
  logging.set_verbosity(logging.INFO)
  trainer.use_compilation_cache()
  if FLAGS.multihost or FLAGS.coordinator_address:
    trainer.initialize_distributed(FLAGS.coordinator_address, FLAGS.num_processes, FLAGS.process_id)
  trainer.train_and_evaluate(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
  app.run(main)
