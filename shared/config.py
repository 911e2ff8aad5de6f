"""Config files: TOML sections mapped onto the typed config dataclasses of each part.

A file looks like ``deploy/slearn.toml`` (every default documented there, equal to the
paper's numbers); each section (``[library]``, ``[planner]``, ``[curriculum]``, ...) sets
fields of one dataclass. Unknown sections or keys are errors, so a typo never passes
silently.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def load(path: str | Path | None) -> dict[str, dict[str, Any]]:
    if path is None:
        return {}
    with open(path, "rb") as f:
        data = tomllib.load(f)
    for k, v in data.items():
        if not isinstance(v, dict):
            raise ValueError(f"{path}: top-level key {k!r} must be a [section]")
    return data


def build(cls: type[T], values: dict[str, Any] | None, section: str = "") -> T:
    """An instance of dataclass ``cls`` from ``values``, rejecting unknown keys."""
    values = dict(values or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise ValueError(f"[{section or cls.__name__}]: unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    for k, v in values.items():
        default = getattr(cls(), k) if _has_defaults(cls) else None
        if isinstance(default, tuple) and isinstance(v, list):
            values[k] = tuple(v)
    return cls(**values)


def _has_defaults(cls) -> bool:
    return all(
        f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        for f in dataclasses.fields(cls)
    )


def check_sections(data: dict[str, Any], known: set[str], path: str = "config") -> None:
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}; known: {sorted(known)}")
