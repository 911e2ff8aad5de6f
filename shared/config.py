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


def field_docs(cls) -> dict[str, str]:
    """The docstrings written under a dataclass's fields (read from its source)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def defaults_toml(sections: dict[str, type], header: str = "") -> str:
    """Every default of every section as commented TOML (the documented settings file)."""
    import textwrap

    out = [header.rstrip() + "\n"] if header else []
    for name, cls in sections.items():
        out.append(f"[{name}]")
        if cls.__doc__:
            out.append(f"# {cls.__doc__.strip().splitlines()[0]}")
        docs = field_docs(cls)
        inst = cls()
        for f in dataclasses.fields(cls):
            value = getattr(inst, f.name)
            if dataclasses.is_dataclass(value) or isinstance(value, dict) or value is None:
                continue
            if f.name in docs:
                out.extend("# " + line for line in textwrap.wrap(docs[f.name], 92))
            out.append(f"{f.name} = {_toml_value(value)}")
        out.append("")
    return "\n".join(out)
