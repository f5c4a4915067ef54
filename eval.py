"""Evaluates a trained run: `python eval.py --config=configs/<name>.py --workdir=DIR
[--protocol=NAME ...] [--checkpoint_step=K]`.

Restores the trainable parameters of the latest (or the given) checkpoint and the frozen base the
config names, runs the protocols (default: the config's eval.protocols) on every eval source,
writes DIR/eval/<protocol>.json and .md and pictures, and prints the tables.
"""

from absl import app, flags, logging
from ml_collections import config_flags

from satjax import evaluate, trainer
from satjax.data import sources as data_sources

config_flags.DEFINE_config_file("config", None, "the run's config file", lock_config=True)
flags.DEFINE_string("workdir", None, "the run's workdir (checkpoints/ inside)")
flags.DEFINE_multi_string("protocol", None, f"protocols to run ({', '.join(evaluate.PROTOCOLS)})")
flags.DEFINE_integer("checkpoint_step", None, "the step to evaluate (default: the latest)")
flags.DEFINE_bool("multihost", False, "join the other processes with jax.distributed.initialize()")
flags.mark_flags_as_required(["config", "workdir"])
FLAGS = flags.FLAGS


def main(argv):
  del argv
  logging.set_verbosity(logging.INFO)
  trainer.quiet_library_logs()
  if FLAGS.multihost:
    trainer.initialize_distributed()
  data_sources.check_paths(FLAGS.config, data=("eval_data",))
  params, step, setup = trainer.restore_for_eval(FLAGS.config, FLAGS.workdir,
                                                 FLAGS.checkpoint_step)
  protocols = tuple(FLAGS.protocol or FLAGS.config.eval.protocols)
  results = evaluate.evaluate(FLAGS.config, params, FLAGS.workdir, protocols, step, setup.mesh)
  for name in protocols:
    print(evaluate.markdown_table(name, results[name]))


if __name__ == "__main__":
  app.run(main)
