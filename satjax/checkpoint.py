"""Checkpoints on disk. The only module that imports orbax."""

import os

import jax
import orbax.checkpoint as ocp


def save_params(directory: str | os.PathLike, params) -> None:
  """Writes a params pytree as an Orbax checkpoint at `directory` (which must not exist)."""
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(os.path.abspath(directory), params)
  checkpointer.wait_until_finished()


def restore_params(directory: str | os.PathLike, target=None):
  """Reads a params pytree written by `save_params`. `target` (arrays or ShapeDtypeStructs with
  shardings) restores straight onto devices; without it, arrays land on the default device."""
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no params checkpoint at {directory}")
  checkpointer = ocp.StandardCheckpointer()
  if target is None:
    return checkpointer.restore(directory)
  return checkpointer.restore(directory, jax.tree.map(ocp.utils.to_shape_dtype_struct, target))
