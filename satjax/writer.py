"""What a run writes beside its checkpoints: metrics.jsonl, TensorBoard events, config.json.

Only process 0 writes; on the others every method is a no-op, so callers need no `if`. TensorBoard
event files come from tensorboardX, which needs no TensorFlow.
"""

import json
import math
import os
import re
from typing import Any

import numpy as np
from absl import logging


def _plain(value: Any) -> Any:
  """JSON-ready numbers: numpy/jax scalars -> Python floats/ints, non-finite floats -> None."""
  if isinstance(value, dict):
    return {k: _plain(v) for k, v in value.items()}
  if isinstance(value, str) or value is None:
    return value
  value = np.asarray(value)
  if value.ndim:
    return value.tolist()
  if np.issubdtype(value.dtype, np.integer) or value.dtype == bool:
    return value.item()
  v = float(value)
  return v if math.isfinite(v) else None


class MetricWriter:
  """purge_step: TensorBoard hides what earlier event files hold of that step and later ones. A
  resumed run passes 1 and writes the rows it keeps again (`tensorboard`): a killed process's
  files may lack the events its writer had not flushed, and hold rows metrics.jsonl drops."""

  def __init__(self, workdir: str | os.PathLike, purge_step: int | None = None):
    import jax  # here: json_lines also serves satjax.viz, which imports no jax
    self.active = jax.process_index() == 0
    self.workdir = os.fspath(workdir)
    self._tb = None
    if self.active:
      os.makedirs(self.workdir, exist_ok=True)
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(os.path.join(self.workdir, "tensorboard"), purge_step=purge_step)

  def write_config(self, config) -> None:
    """The resolved config as config.json (what was run, overrides included)."""
    if self.active:
      write_whole(os.path.join(self.workdir, "config.json"),
                  config.to_json_best_effort(indent=2, sort_keys=True))

  def write(self, step: int, row: dict[str, Any], filename: str = "metrics.jsonl") -> None:
    """Appends {"step": step, **row} to workdir/filename and logs the numbers to TensorBoard."""
    if not self.active:
      return
    row = {"step": int(step), **_plain(row)}
    with open(os.path.join(self.workdir, filename), "a") as f:
      f.write(json.dumps(row) + "\n")
    self.tensorboard(row, filename)

  def tensorboard(self, row: dict[str, Any], filename: str = "metrics.jsonl") -> None:
    """Logs the numbers of a row of `filename` ({"step": ..., ...}) to TensorBoard alone."""
    step = row["step"]
    if self._tb is not None:
      prefix = "" if filename == "metrics.jsonl" else os.path.splitext(filename)[0] + "/"
      for key, value in row.items():
        if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
          self._tb.add_scalar(tag(prefix + key), value, int(step))

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
      self._tb = None


def write_whole(path: str | os.PathLike, text: str) -> None:
  """Writes `text` to `path` whole or not at all: into a file beside it, then renamed over it. A
  reader (a resumed run reading its log, a sweep asking which results exist) never finds it cut
  short by a kill or a full disk, nor an earlier whole version lost."""
  path = os.fspath(path)
  partial = f"{path}.partial"
  try:
    with open(partial, "w") as f:
      f.write(text)
    os.replace(partial, path)
  except BaseException:
    if os.path.exists(partial):
      os.remove(partial)
    raise


def tag(name: str) -> str:
  """A TensorBoard tag: letters, digits and . _ - / only (rows like "Start (GPS prior)" have more)."""
  return re.sub(r"[^A-Za-z0-9._/-]+", "_", name).strip("_")


def json_lines(path: str | os.PathLike) -> list[tuple[int, Any]]:
  """(line number, value) of every non-blank line of a JSON-lines file. A last line without its
  newline that is not JSON, a write cut short (a killed run, or one still writing it), is left
  out with a warning; any other line that is not JSON raises a ValueError naming it."""
  with open(path) as f:
    lines = f.read().split("\n")
  out = []
  for n, line in enumerate(lines, 1):
    if not line.strip():
      continue
    try:
      out.append((n, json.loads(line)))
    except json.JSONDecodeError as e:
      if n < len(lines):
        raise ValueError(f"{path}:{n}: not a JSON line ({e.msg})") from None
      logging.warning("%s:%d: a line cut short, left out (%s)", path, n, e.msg)
  return out


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
  """The rows of a metrics.jsonl (`json_lines`)."""
  return [row for _, row in json_lines(path)]
