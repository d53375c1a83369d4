"""The scenario field reference, generated from the configuration schema.

Every field of :class:`apc_drake.config.Scenario` (and its sections) is documented where
it is declared: its type, its default, its physical range (:func:`apc_drake.config.ranged`)
and the docstring under it.  :func:`field_reference` turns that into one Markdown page,
``docs/scenario_fields.md``, written by ``apc fields -o docs/scenario_fields.md``; a test
regenerates it and compares, so the page cannot drift from the code.
"""

from __future__ import annotations

import ast
import dataclasses as dc
import functools
import inspect
import textwrap
import typing

import numpy as np

from apc_drake import config, yamlcheck


@functools.lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """The attribute docstrings of dataclass ``cls``: the string literal right under
    each field (Sphinx's convention), by field name."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _type_name(tp) -> str:
    options = yamlcheck._distribution_options(tp)
    if options:                # Drake's DistributionVariant and DistributionVectorVariant
        args = typing.get_args(tp)
        plain = ["a number"] if float in args else ["a list"] if np.ndarray in args else []
        return ("Drake distribution: " + ", ".join(plain + [f"`!{t}`" for t in options])
                + (" (optional)" if type(None) in args else ""))
    origin = typing.get_origin(tp)
    if origin is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        names = " or ".join(_type_name(a) for a in args)
        return f"{names} (optional)" if len(args) < len(typing.get_args(tp)) else names
    if origin is list:
        (arg,) = typing.get_args(tp) or (typing.Any,)
        return f"list of {_type_name(arg)}"
    return getattr(tp, "__name__", str(tp))


def _default(f: dc.Field):
    if f.default is not dc.MISSING:
        return f.default
    if f.default_factory is not dc.MISSING:
        return f.default_factory()
    return None


def _value_text(value) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"' if value else '""'
    if isinstance(value, list):
        return "[" + ", ".join(_value_text(v) for v in value) + "]" if value else "[]"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _range_text(meta) -> str:
    if "range" not in meta:
        return ""
    low, high = meta["range"]
    text = f"[{low:g}, {high:g}] {meta['unit']}".rstrip()
    if meta.get("magnitude"):
        text = "|x| in " + text
    if meta.get("zero_unused"):
        text += ", or 0 (unused)"
    return text


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _section(path: str, cls, instance, out: list[str]) -> None:
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    rows, subsections = [], []
    for f in dc.fields(cls):
        where = f"{path}.{f.name}" if path else f.name
        value = getattr(instance, f.name)
        tp = hints.get(f.name, f.type)
        if dc.is_dataclass(value):
            subsections.append((where, type(value), value))
            continue
        if hasattr(type(value), "__fields__") and type(value).__module__.startswith("pydrake"):
            # Drake's own struct: its fields and defaults are Drake's (and change with
            # its version), documented by Drake
            rows.append(f"| `{where}` | Drake's `{type(value).__name__}` | Drake's | | "
                        f"{_cell(docs.get(f.name, ''))} |")
            continue
        if typing.get_origin(tp) is list and dc.is_dataclass(typing.get_args(tp)[0]):
            item = typing.get_args(tp)[0]
            rows.append(f"| `{where}` | list of `{item.__name__}` (below) | "
                        f"{_cell(_value_text(_default(f)))} | | {_cell(docs.get(f.name, ''))} |")
            subsections.append((f"{where}[]", item, item()))
            continue
        rows.append(f"| `{where}` | {_type_name(tp)} | {_cell(_value_text(_default(f)))} | "
                    f"{_cell(_range_text(f.metadata))} | {_cell(docs.get(f.name, ''))} |")
    title = path or "top level"
    out.append(f"## `{title}`" if path else "## Top level")
    out.append("")
    doc = inspect.getdoc(cls) if cls is not config.Scenario else None
    if doc and path:
        out.append(" ".join(doc.split("\n\n")[0].split()))
        out.append("")
    if rows:
        out.append("| field | type | default | range | meaning |")
        out.append("|---|---|---|---|---|")
        out.extend(rows)
        out.append("")
    for where, sub_cls, sub_value in subsections:
        _section(where, sub_cls, sub_value, out)


def field_reference() -> str:
    """Every scenario field as one Markdown page: path, type, default, physical range,
    meaning, section by section, in the order of :class:`apc_drake.config.Scenario`."""
    out = ["# Scenario fields",
           "",
           "Generated from the configuration schema (`apc_drake/config.py`) by "
           "`apc fields -o docs/scenario_fields.md`; the tests regenerate it and compare, "
           "so it matches the code.  A scenario YAML file (`diagrams/*.yaml`) sets any of "
           "these fields; `--set '{section: {field: value}}'` overrides them on the command "
           "line.  Defaults are the values of a field left out; a range is checked before "
           "any run (a value outside it is a configuration error naming the field).",
           ""]
    _section("", config.Scenario, config.Scenario(), out)
    return "\n".join(out).rstrip() + "\n"
