"""What the command lines share: flag parsing that answers a bad `--config` in one line.

ml_collections' config flags turn a misspelt override (`--config.data.imag_size=...`) into a
50-line traceback, wrap a config argument's error (`:smok`) in a traceback of their own, and
defer a missing config file until the config is first read. `parse_flags`, `app.run`'s
flags_parser in train.py, eval.py and `python -m satjax.predict`, says each in one line naming
the flag (absl's own flag errors keep its help hint after it), a stray positional argument and
an empty --workdir or --out, and exits 1; an override given twice takes its last value, as every
other flag does. And the flags by which train.py and eval.py join the processes of a multi-host
run.
"""

import os
import sys

from absl import flags


def _unwrap(error: BaseException) -> tuple[BaseException, str]:
  """The innermost error of config_flags' layers (an AttributeError holding a KeyError holding
  the did-you-mean text) and its text."""
  while len(error.args) == 1 and isinstance(error.args[0], BaseException):
    error = error.args[0]
  text = error.args[0] if len(error.args) == 1 and isinstance(error.args[0], str) else str(error)
  return error, text


def error_text(error: BaseException) -> str:
  """The text of an error config_flags raised, unwrapped."""
  error, text = _unwrap(error)
  return f"no such config field {text}" if isinstance(error, KeyError) else _untraced(text)


def _untraced(text: str) -> str:
  """A config file's own error, which absl's message quotes with its traceback: the message's
  first line and the error's last."""
  if "Traceback (most recent call last)" not in text:
    return text
  lines = [line for line in text.splitlines() if line.strip()]
  return f"{lines[0].split(': Error whilst')[0]}: {lines[-1]}"


def _override(argv: list[str], error: BaseException) -> str:
  """The --config.a.b flag of argv that an error is about: the one naming the field a KeyError's
  text starts with, else the only override there is, else all of them."""
  overrides = [arg.split("=")[0] for arg in argv if arg.startswith("--config.")]
  field = _unwrap(error)[1].split("\n")[0].strip("'\" ")
  candidates = [name for name in overrides if field in name.split(".")] or overrides
  if len(candidates) == 1:
    return candidates[0]
  return f"one of {', '.join(candidates)}" if candidates else "--config"


def _config_file(argv: list[str]) -> str:
  """The file of argv's (last) --config, without its :arguments ("" without one)."""
  path = ""
  for arg, after in zip(argv, [*argv[1:], ""]):
    if arg.startswith("--config="):
      path = arg.split("=", 1)[1]
    elif arg == "--config":
      path = after
  return path.partition(":")[0]


def _awaits_value(arg: str) -> bool:
  return arg.startswith("--config.") and "=" not in arg


def last_wins(args: list[str]) -> list[str]:
  """args less the --config.KEY=VALUE flags a later --config. flag replaces (its key or a
  parent's): given twice, ml_collections joins a tuple field's values and refuses a parent
  after its child, where absl takes any other flag's last value. `--config.KEY VALUE`, which
  absl takes too, comes back as `--config.KEY=VALUE`."""
  joined = []
  for arg in args:
    if joined and _awaits_value(joined[-1]) and not arg.startswith("--"):
      joined[-1] += f"={arg}"
    else:
      joined.append(arg)
  args = joined
  keys = [a.partition("=")[0] if a.startswith("--config.") else "" for a in args]
  return [a for i, (a, key) in enumerate(zip(args, keys))
          if not (key and "=" in a and any(
              later and (key == later or key.startswith(later + ".")) for later in keys[i + 1:]))]


def define_process_flags() -> None:
  """The flags by which train.py and eval.py join the other processes of one run."""
  flags.DEFINE_bool("multihost", False, "join the other processes with jax.distributed.initialize()")
  flags.DEFINE_string("coordinator_address", None, "host:port of process 0 (implies --multihost)")
  flags.DEFINE_integer("num_processes", None, "number of processes (with --coordinator_address)")
  flags.DEFINE_integer("process_id", None, "this process's id (with --coordinator_address)")


def join_processes(program: str) -> None:
  """jax.distributed.initialize as `define_process_flags`' flags ask. A process count or id
  without --coordinator_address or --multihost is refused: it would run alone, every such
  process into the same folders."""
  f = flags.FLAGS
  if not (f.multihost or f.coordinator_address):
    alone = [f"--{name}" for name in ("num_processes", "process_id") if f[name].value is not None]
    if alone:
      sys.exit(f"{program}: {' and '.join(alone)} need{'s' * (len(alone) == 1)} "
               "--coordinator_address=host:port (or --multihost, where JAX finds the cluster) "
               "to join the other processes")
    return
  from satjax import hosts, trainer
  trainer.initialize_distributed(f.coordinator_address, f.num_processes, f.process_id)
  hosts.watch_for_failures(program)


FOLDER_FLAGS = ("workdir", "out")  # the folders the command lines write into


def parse_flags(argv: list[str], values: flags.FlagValues | None = None) -> list[str]:
  """absl's flag parsing of argv (program name first) into `values` (default: the process's
  flags); returns what is left, as app.run wants. A repeated --config override's last value wins:
  argv loses the earlier ones in place, as config_flags reads the overrides' order from sys.argv
  (which app.run passes here)."""
  program = os.path.basename(argv[0])
  argv[1:] = last_wins(argv[1:])
  values = flags.FLAGS if values is None else values
  config_file = _config_file(argv)
  if config_file and not os.path.isfile(config_file):  # else config_flags defers it: a traceback
    sys.exit(f"{program}: --config: no such file {config_file!r}")
  try:
    rest = values(argv)
  except flags.Error as e:
    text = _untraced(str(e))
    if "as a ConfigDict" in text:  # a dict field (eval.baselines, say) given one value
      text += "; that field is a dict: give it whole, as --config.a.b=\"{'key': value}\""
    sys.exit(f"{program}: {text}\nPass --helpshort or --helpfull to see help on flags.")
  except (AttributeError, KeyError, TypeError, ValueError) as e:  # an override that does not fit
    text = " ".join(error_text(e).replace("\n", "; ").split())
    sys.exit(f"{program}: {_override(argv, e)}: {text}")
  empty = [f"--{name}" for name in FOLDER_FLAGS if name in values and values[name].value == ""]
  if empty:  # os.path.join("", ...) is the current folder: the run would land in the repo
    sys.exit(f"{program}: {empty[0]} is empty (an unset shell variable?): name a folder")
  if len(rest) > 1:  # `--protocol a b` would drop b: no command here takes positional arguments
    sys.exit(f"{program}: unexpected arguments {rest[1:]}: give every value with its own flag, "
             "--name=value")
  return rest
