"""ConfigDict <-> frozen dataclasses, for settings that are static arguments of jitted functions.

Configs (`configs/*.py`) are ConfigDicts: printable, overridable from the command line, locked. The
code that jit compiles takes hashable frozen dataclasses instead. One generic converter joins the two,
so every module declares its settings once, as a dataclass with defaults, and `default_config()` is
`to_config(TheDataclass())`.
"""

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import ml_collections

T = TypeVar("T")


def _freeze(value: Any) -> Any:
  """Lists (and tuples of lists) -> tuples, so the dataclass stays hashable."""
  if isinstance(value, (list, tuple)):
    return tuple(_freeze(v) for v in value)
  return value


def to_dataclass(cls: type[T], config: Mapping[str, Any] | ml_collections.ConfigDict,
                 where: str | None = None) -> T:
  """Builds `cls` from a ConfigDict or mapping.

  Nested dataclass fields are built recursively, lists become tuples, keys the config leaves out take
  the dataclass defaults, and a key the dataclass does not have is an error naming it. With `where`
  (the block's path, "config.model"), a value the dataclass refuses is a ValueError naming it.
  """
  data = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else dict(config)
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(data) - names)
  if unknown:
    raise KeyError(f"{cls.__name__} has no field(s) {unknown}; its fields are {sorted(names)}")
  try:
    kwargs = {}
    for name, value in data.items():
      hint = hints[name]
      if dataclasses.is_dataclass(hint) and not dataclasses.is_dataclass(value):
        value = to_dataclass(hint, value)
      kwargs[name] = _freeze(value)
    return cls(**kwargs)
  except ValueError as e:  # a nested dataclass's too: its message names its class or field
    if where is None:
      raise
    raise ValueError(f"{where}: {e}") from e


def to_config(instance: Any) -> ml_collections.ConfigDict:
  """The ConfigDict of a dataclass instance (nested dataclasses become nested ConfigDicts)."""
  if not dataclasses.is_dataclass(instance):
    raise TypeError(f"to_config needs a dataclass instance, got {type(instance).__name__}")
  return ml_collections.ConfigDict(dataclasses.asdict(instance))
