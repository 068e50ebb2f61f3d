"""Helpers shared by every part's config schema (the students', the teacher's, the run's).

Each part defines its own dataclass schemas next to its code (``ldpd.students.config``,
``ldpd.teacher.config``); ``ldpd.config`` assembles the run's config from them. This module is
below all of them: it imports nothing of ldpd.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import field
from enum import StrEnum
from typing import Any

from omegaconf import DictConfig, OmegaConf


class ExperimentConfigError(ValueError):
    """A bad experiment setting; the message names the key and the allowed values."""


def settable(src: type, name: str) -> type:
    """A settable copy of the frozen dataclass ``src`` (same field names, types and defaults,
    read from ``src``: the one definition) for Hydra, which cannot override a frozen node."""
    hints = typing.get_type_hints(src)
    cls = dataclasses.make_dataclass(
        name, [(f.name, hints[f.name], field(default=f.default)) for f in dataclasses.fields(src)])
    cls.__module__ = src.__module__
    cls.__doc__ = f"``{src.__module__}.{src.__qualname__}``'s fields, settable by Hydra."
    return cls


def nested_config(values: Any, cls: type):
    """``cls`` (a frozen dataclass: EnhancerConfig, ExpertConfig) from a node, dict or None;
    lists become tuples where the field's default is a tuple (hashable, as ``cls`` expects)."""
    if values is None:
        return cls()
    if isinstance(values, cls):
        return values
    d = plain(values)
    allowed = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ValueError(f"unknown keys {unknown}; allowed: {', '.join(allowed)}")
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    return cls(**{k: tuple(v) if isinstance(defaults[k], tuple) and isinstance(v, list) else v
                  for k, v in d.items()})


def plain(values: Any) -> dict:
    """A plain dict (str values for Enums) from a DictConfig, a dataclass or a mapping."""
    if values is None:
        return {}
    if isinstance(values, DictConfig):
        return OmegaConf.to_container(values, resolve=True, enum_to_str=True)
    if dataclasses.is_dataclass(values) and not isinstance(values, type):
        return plain(OmegaConf.structured(values))
    return {k: (plain(v) if isinstance(v, DictConfig) or (dataclasses.is_dataclass(v)
                                                          and not isinstance(v, type))
                else str(v) if isinstance(v, StrEnum) else v)
            for k, v in dict(values).items()}
