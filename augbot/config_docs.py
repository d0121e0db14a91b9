"""The table of config keys, made from the config model itself.

Every key of the root config (:func:`augbot.config.config_model`: the shared sections and every
registered estimator's), with its default and the ``#:`` comment written above it in the model's
own module (a section without one is described by its docstring's first paragraph). The docs'
configuration reference is this table (``python -m augbot.cli.reference docs`` writes it; a test
fails when the page differs), so it cannot drift from the program.
"""

from __future__ import annotations

import ast
import inspect
import textwrap
import types
import typing
from collections.abc import Iterator
from typing import Any, NamedTuple

from pydantic import BaseModel

from augbot.config import config_model


class Row(NamedTuple):
    key: str
    default: str
    meaning: str


def field_docs(model: type[BaseModel]) -> dict[str, str]:
    """The ``#:`` comment lines right above each field of ``model`` (or of the base class that
    declares it), joined."""
    docs: dict[str, str] = {}
    for cls in reversed(model.__mro__):
        if isinstance(cls, type) and issubclass(cls, BaseModel) and cls is not BaseModel:
            docs.update(_own_docs(cls))
    return docs


def _own_docs(model: type[BaseModel]) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(model))
    except (OSError, TypeError):
        return {}
    lines = source.splitlines()
    docs: dict[str, str] = {}
    for node in ast.parse(source).body[0].body:  # type: ignore[attr-defined]
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            above: list[str] = []
            k = node.lineno - 2
            while k >= 0 and lines[k].strip().startswith("#:"):
                above.insert(0, lines[k].strip()[2:].strip())
                k -= 1
            if above:
                docs[node.target.id] = " ".join(above)
    return docs


def _model_in(annotation: Any) -> tuple[str, type[BaseModel]] | None:
    """('', M) for a model, ('[]', M) for a list of them, ('.<id>', M) for a dict of them."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "", annotation
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is list and args and isinstance(args[0], type) and issubclass(args[0], BaseModel):
        return "[]", args[0]
    if origin is dict and len(args) == 2:
        inner = args[1]
        if isinstance(inner, type) and issubclass(inner, BaseModel):
            return ".<id>", inner
    return None


def _default(field: Any) -> str:
    if field.default_factory is not None:
        value = field.default_factory()
    elif field.is_required():
        return "required"
    else:
        value = field.default
    return _literal(value)


def _literal(value: Any) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, BaseModel):
        return "(a table)"
    if isinstance(value, dict):
        return "none" if not value else _entries(len(value))
    if isinstance(value, list | tuple):
        if not value:
            return "none"
        if all(isinstance(v, BaseModel) for v in value):
            return _entries(len(value))
        text = "[" + ", ".join(_literal(v) for v in value) + "]"
        return text if len(text) <= 48 else _entries(len(value))
    return str(value)


def _entries(count: int) -> str:
    return "1 entry" if count == 1 else f"{count} entries"


def rows(model: type[BaseModel] | None = None, prefix: str = "") -> Iterator[Row]:
    """Every key under ``model`` (the root by default): nested tables flattened to dotted keys."""
    model = model or config_model()
    docs = field_docs(model)
    for name, field in model.model_fields.items():
        key = f"{prefix}{name}"
        nested = _model_in(_unoptional(field.annotation))
        if nested is not None:
            suffix, inner = nested
            if suffix:  # a list or dict of tables: the entry's keys, after a row for the whole
                yield Row(key, _default(field), docs.get(name, _first_line(inner)))
            yield from rows(inner, f"{key}{suffix}.")
            continue
        yield Row(key, _default(field), docs.get(name, ""))


def _unoptional(annotation: Any) -> Any:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        kept = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(kept) == 1:
            return kept[0]
    return annotation


def _first_line(model: type[BaseModel]) -> str:
    return " ".join((model.__doc__ or "").strip().split("\n\n")[0].split())


def table() -> str:
    """The Markdown table, one row per key."""
    lines = ["| key | default | meaning |", "|---|---|---|"]
    for row in rows():
        meaning = row.meaning.replace("|", "\\|")
        lines.append(f"| `{row.key}` | `{row.default}` | {meaning} |")
    return "\n".join(lines)
