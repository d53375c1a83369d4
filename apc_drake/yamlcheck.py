"""Field-by-field checks of scenario YAML before Drake's typed loader reads it.

Drake's ``yaml_load_typed`` does the loading; this module reads the same text into
PyYAML's node tree first (no values are constructed) and walks it against the scenario
schema, so that every problem is reported with the dotted field path and where it came
from (file and line, or which ``--set`` snippet):

* YAML syntax errors, empty documents and snippets;
* duplicate keys (Drake's loader would keep the last one silently);
* unknown fields, with the known ones listed;
* the wrong kind of node (a number where a section is expected, a list where a number
  is, null);
* scalars that are not a number, an integer, a boolean or a string as the field needs
  (quoted numbers count as strings).
* Drake's distributions (the ``uncertainty`` section, fields typed
  :data:`apc_drake.config.DistributionVariant` or ``DistributionVector3Variant``): the
  tag (``!Uniform``, ``!Gaussian``, ...) must be one the field takes, the mapping must
  have exactly that distribution's keys (Drake's loader would leave a missing one at its
  default, uninitialized memory for the vector ones), and a vector the field's size; a
  tag anywhere else is refused.

Each of these is what Drake's loader lacks, not a second loader: on its own it reports
an unknown field without its section, a duplicate key not at all, a wrong scalar without
its field (``could not convert string to float: 'abc'``) and a wrong kind of node as a
bare ``AssertionError`` or ``TypeError``, and never a line
(``tests/test_bad_input.py::test_drakes_loader_alone_does_not_say_which_field`` keeps
that true; when Drake's messages name the field and line, these checks can go).
Values are still loaded by Drake's ``yaml_load_typed`` only.

It also records, for every field a source sets, which source set it last
(:class:`Provenance`), so a semantic error found later by ``validate`` can say where the
offending value came from.  Non-finite numbers (``.nan``, ``.inf``) pass here: the
validation rejects them with the field's rule.
"""

from __future__ import annotations

import dataclasses as dc
import re
import typing
from pathlib import Path

import numpy as np
import yaml
from pydrake.common import pretty_class_name


class YamlFieldError(ValueError):
    """One problem in the scenario YAML: ``path`` (dotted field path, "" for the
    document), ``problem`` and ``where`` (file and line, or the --set snippet)."""

    def __init__(self, path: str, problem: str, where: str):
        self.path, self.problem, self.where = path, problem, where
        prefix = f"{path}: " if path else ""
        super().__init__(f"{prefix}{problem} ({where})")


_FLOAT = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$")
_SPECIAL_FLOAT = re.compile(r"^[-+]?\.(inf|Inf|INF)$|^\.(nan|NaN|NAN)$")
_INT = re.compile(r"^[-+]?[0-9]+$")
_BOOL = {"true", "false", "True", "False", "TRUE", "FALSE"}
_NULL = {"", "~", "null", "Null", "NULL"}


@dc.dataclass
class Source:
    """One YAML text: ``label`` says where it came from in messages."""

    text: str
    label: str
    first_line: int = 1          # for a file: line numbers are reported as they are

    def where(self, node) -> str:
        if node is None or self.label.startswith("--set"):
            return self.label
        return f"{self.label}, line {node.start_mark.line + self.first_line}"


class Provenance(dict):
    """Dotted field path -> description of the source that set it last."""

    def source_of(self, path: str) -> str | None:
        """Where ``path`` (or the nearest enclosing field that a source set) came from;
        for a section no source set as a whole, the sources of the fields inside it that
        were set (a rule on the section as a whole, e.g. "cannot hover", names them)."""
        p = path
        while p:
            if p in self:
                return self[p]
            p = p.rsplit(".", 1)[0] if "." in p else (p.split("[", 1)[0] if "[" in p else "")
        inside = sorted(k for k in self if k.startswith(path + ".") or k.startswith(path + "["))
        if not inside:
            return None
        by_source: dict = {}
        for k in inside:
            by_source.setdefault(self[k], []).append(k)
        return "; ".join(f"{', '.join(ks)} from {src}" for src, ks in by_source.items())


def file_source(path) -> Source:
    """The YAML file ``path`` as a :class:`Source`, or a :class:`YamlFieldError` saying
    why it cannot be read."""
    p = Path(path)
    if not p.exists():
        raise YamlFieldError("", "no such file", str(path))
    if p.is_dir():
        raise YamlFieldError("", "is a directory, not a scenario YAML file", str(path))
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise YamlFieldError("", f"cannot be read: {exc}", str(path)) from None
    return Source(text, str(path))


def snippet_source(text: str, index: int) -> Source:
    """The ``--set`` snippet number ``index``; a one-line mapping with dotted keys
    (``simulation.duration: 3.0``, as ``--axis`` takes them) is read as the nested
    mapping it names (``{simulation: {duration: 3.0}}``)."""
    shown = text if len(text) <= 80 else text[:77] + "..."
    return Source(_undot(text), f"--set #{index} {shown!r}")


def _undot(text: str) -> str:
    """``a.b: v, c: w`` -> ``{a: {b: v}, c: w}`` for a one-line YAML mapping whose keys
    hold dots (each value's own text kept as written); anything else unchanged."""
    if "\n" in text.strip():
        return text
    try:
        node = yaml.compose(text if text.strip().startswith("{") else "{" + text + "}",
                            Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return text
    if not isinstance(node, yaml.MappingNode) or not any(
            isinstance(k, yaml.ScalarNode) and "." in k.value for k, _ in node.value):
        return text
    src = text if text.strip().startswith("{") else "{" + text + "}"
    tree: dict = {}
    for k, v in node.value:
        if not isinstance(k, yaml.ScalarNode):
            return text
        *parents, leaf = k.value.split(".")
        at = tree
        for name in parents:
            at = at.setdefault(name, {})
            if not isinstance(at, dict):
                return text        # a key given both as a value and as a parent
        at[leaf] = src[v.start_mark.index:v.end_mark.index]

    def emit(t):
        return "{" + ", ".join(f"{key}: {emit(val) if isinstance(val, dict) else val}"
                               for key, val in t.items()) + "}"
    return emit(tree)


def check(source: Source, schema, provenance: Provenance | None = None) -> None:
    """Walk ``source`` against the dataclass ``schema``; raise :class:`YamlFieldError`
    on the first problem, record what it sets into ``provenance``."""
    if not source.text.strip():
        raise YamlFieldError("", "is empty (give a YAML mapping, e.g. 'controller: pac')",
                             source.label)
    try:
        node = yaml.compose(source.text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f", line {mark.line + 1}" if mark is not None and not \
            source.label.startswith("--set") else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise YamlFieldError("", f"is not valid YAML: {problem}", source.label + line) from None
    if node is None:
        raise YamlFieldError("", "is empty (give a YAML mapping, e.g. 'controller: pac')",
                             source.label)
    _walk(node, schema, "", source, provenance if provenance is not None else Provenance())


# --------------------------------------------------------------------------- the walk
def _fields(schema) -> dict:
    """{name: type} of a dataclass or of a pydrake config class (``__fields__``)."""
    if dc.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        return {f.name: hints[f.name] for f in dc.fields(schema)}
    fields = getattr(schema, "__fields__", None)
    if fields is not None:
        return {f.name: f.type for f in fields}
    return {}


def _is_section(tp) -> bool:
    return dc.is_dataclass(tp) or (isinstance(tp, type) and hasattr(tp, "__fields__"))


def _kind(node) -> str:
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    if _is_null(node):
        return "empty (null)"
    return f"{node.value!r}"


def _is_null(node) -> bool:
    return isinstance(node, yaml.ScalarNode) and node.style is None and node.value in _NULL


def _walk(node, tp, path: str, source: Source, provenance: Provenance) -> None:
    where = source.where(node)
    if _distribution_options(tp):
        _walk_distribution(node, tp, path, source, provenance)
        return
    if isinstance(node.tag, str) and node.tag.startswith("!"):
        raise YamlFieldError(path, f"a tag ({node.tag}) is allowed only on a distribution "
                                   "field (the uncertainty section)", where)
    if _is_section(tp):
        if not isinstance(node, yaml.MappingNode):
            name = path or "the scenario"
            raise YamlFieldError(path, f"must be a mapping of the fields of {name} "
                                       f"(e.g. {{{next(iter(_fields(tp)), 'key')}: ...}}), "
                                       f"got {_kind(node)}", where)
        fields = _fields(tp)
        seen = {}
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                raise YamlFieldError(path, "has a key that is not a name", where)
            key = key_node.value
            full = f"{path}.{key}" if path else key
            if key in seen:
                raise YamlFieldError(full, f"is given twice (also {seen[key]})",
                                     source.where(key_node))
            seen[key] = source.where(key_node)
            if key not in fields:
                known = ", ".join(sorted(fields))
                raise YamlFieldError(full, f"unknown field (known in {path or 'the scenario'}:"
                                           f" {known})", source.where(key_node))
            _walk(value_node, fields[key], full, source, provenance)
        if path:
            provenance[path] = where
        return
    provenance[path] = where
    if tp is np.ndarray:                      # Drake's Rgba: {rgba: [r, g, b(, a)]}
        if not isinstance(node, yaml.SequenceNode):
            raise YamlFieldError(path, f"must be a list of numbers, got {_kind(node)}", where)
        for i, child in enumerate(node.value):
            _walk(child, float, f"{path}[{i}]", source, provenance)
        if path.endswith("rgba"):
            if len(node.value) not in (3, 4):
                raise YamlFieldError(path, f"must have 3 or 4 elements (red, green, blue, "
                                           f"alpha), got {len(node.value)}", where)
            for i, child in enumerate(node.value):
                if not 0.0 <= _number(child.value) <= 1.0:
                    raise YamlFieldError(f"{path}[{i}]", f"must be in [0, 1], got "
                                                        f"{child.value!r}", where)
        return
    origin = typing.get_origin(tp)
    if origin is list:
        (item,) = typing.get_args(tp) or (typing.Any,)
        if not isinstance(node, yaml.SequenceNode):
            raise YamlFieldError(path, f"must be a list, got {_kind(node)}", where)
        for i, child in enumerate(node.value):
            _walk(child, item, f"{path}[{i}]", source, provenance)
        return
    if origin is typing.Union:
        options = [t for t in typing.get_args(tp) if t is not type(None)]
        errors = []
        for option in options:
            try:
                _walk(node, option, path, source, provenance)
                return
            except YamlFieldError as exc:
                errors.append(exc.problem)
        raise YamlFieldError(path, " or ".join(errors), where)
    if tp not in (float, int, bool, str):
        return            # other types (Drake's Rgba and the like): left to Drake's loader
    if not isinstance(node, yaml.ScalarNode):
        raise YamlFieldError(path, f"must be {_expected(tp)}, got {_kind(node)}", where)
    if _is_null(node):
        raise YamlFieldError(path, f"must be {_expected(tp)}, got an empty value (null)",
                             where)
    # (PyYAML resolves YAML 1.1 tags, "1e7" included as a string; Drake's loader reads the
    # text, so the decision is made on the text itself, quoted or not)
    quoted = node.style in ("'", '"')
    value = node.value
    if tp is float:
        if quoted or not (_FLOAT.match(value) or _SPECIAL_FLOAT.match(value)):
            raise YamlFieldError(path, f"must be a number, got {value!r}", where)
    elif tp is int:
        if quoted or not _INT.match(value):
            raise YamlFieldError(path, f"must be an integer, got {value!r}", where)
    elif tp is bool:
        if quoted or value not in _BOOL:
            raise YamlFieldError(path, f"must be true or false, got {value!r}", where)
    elif tp is str and not quoted:
        # Drake's loader takes a plain scalar as YAML resolves it: 123, 1.5, .nan, yes,
        # on are not strings to it
        tag = _RESOLVER.resolve(yaml.ScalarNode, value, (True, False))
        if tag != "tag:yaml.org,2002:str" and path in NAMED_CHOICES:
            raise YamlFieldError(path, f"must be one of {', '.join(NAMED_CHOICES[path])}, "
                                       f"got {value!r}", where)
        if tag != "tag:yaml.org,2002:str":
            kind = tag.rsplit(":", 1)[-1]
            raise YamlFieldError(path, f"must be a string, got {value!r} (YAML reads it as "
                                       f"a {kind}; quote it to mean the text)", where)


_RESOLVER = yaml.resolver.Resolver()


# ------------------------------------------------------------ Drake's distributions
def _tag_name(cls) -> str:
    """The YAML tag Drake's loader reads for ``cls`` (``GaussianVector[3]``:
    ``GaussianVector``)."""
    return pretty_class_name(cls).split("[", 1)[0]


def _template_size(cls) -> int | None:
    """N of a Drake vector distribution ``GaussianVector[N]`` (None for the others)."""
    name = pretty_class_name(cls)
    return int(name.split("[", 1)[1].rstrip("]")) if "[" in name and \
        name.split("[", 1)[1].rstrip("]").isdigit() else None


def _distribution_options(tp) -> dict:
    """{tag: class} of a field typed as one of Drake's distribution variants
    (``typing.Union`` of tagged schema classes, as :data:`apc_drake.config.
    DistributionVariant`), or {} for any other type."""
    if typing.get_origin(tp) is not typing.Union:
        return {}
    return {_tag_name(t): t for t in typing.get_args(tp)
            if isinstance(t, type) and t.__module__.startswith("pydrake.common.schema")}


def _walk_distribution(node, tp, path: str, source: Source, provenance: Provenance) -> None:
    """A distribution field: null (unset), a plain number or list of numbers (the value
    itself), or a mapping with the tag of one of Drake's distributions and exactly that
    distribution's keys."""
    where = source.where(node)
    provenance[path] = where
    options = _distribution_options(tp)
    args = typing.get_args(tp)
    plain = [t for t in args if t in (float, np.ndarray)]
    accepted = ", ".join(f"!{t}" for t in options)
    size = next((n for n in map(_template_size, options.values()) if n), None)
    plain_text = ({float: "a number", np.ndarray: f"a list of {size} numbers"}[plain[0]]
                  if plain else "")
    tag = node.tag if isinstance(node.tag, str) and node.tag.startswith("!") else None
    if tag is None:
        if _is_null(node) and type(None) in args:
            return
        if isinstance(node, yaml.MappingNode):
            raise YamlFieldError(path, f"a distribution needs its tag, one of {accepted} "
                                       f"(e.g. !Uniform {{min: 0.9, max: 1.1}}), or give "
                                       f"{plain_text}", where)
        if not plain:
            raise YamlFieldError(path, f"must be one of {accepted}, got {_kind(node)}", where)
        _walk(node, plain[0], path, source, provenance)
        if plain[0] is np.ndarray and size and len(node.value) != size:
            raise YamlFieldError(path, f"needs {size} numbers, got {len(node.value)}", where)
        return
    name = tag[1:]
    if name not in options:
        raise YamlFieldError(path, f"unknown distribution tag {tag}: this field takes "
                                   f"{accepted}" + (f" or {plain_text}" if plain_text else ""),
                             where)
    cls = options[name]
    keys = [f.name for f in cls.__fields__]
    example = ", ".join(f"{k}: ..." for k in keys)
    if not isinstance(node, yaml.MappingNode):
        raise YamlFieldError(path, f"{tag} needs a mapping {{{example}}}, got {_kind(node)}",
                             where)
    untagged = yaml.MappingNode("tag:yaml.org,2002:map", node.value, node.start_mark,
                                node.end_mark, node.flow_style)
    _walk(untagged, cls, path, source, provenance)
    given = {k.value for k, _ in node.value}
    missing = [k for k in keys if k not in given]
    if missing:
        raise YamlFieldError(path, f"{tag} needs {', '.join(missing)} too "
                                   f"({tag} {{{example}}})", where)
    n = _template_size(cls)
    for key_node, value_node in node.value:
        if n and isinstance(value_node, yaml.SequenceNode):
            count = len(value_node.value)
            if count != n and not (key_node.value == "stddev" and count == 1):
                one = " (or 1, the same for all)" if key_node.value == "stddev" else ""
                raise YamlFieldError(f"{path}.{key_node.value}",
                                     f"needs {n} numbers{one}, got {count}",
                                     source.where(value_node))

NAMED_CHOICES = {"estimation": ("perfect", "ukf")}
"""String fields that name one of a few choices: a plain ``true`` or a number there is
refused with the choices, not with advice to quote it."""


def _number(text: str) -> float:
    """The value of a YAML number's text (``.nan``, ``.inf`` included)."""
    t = text.lower().lstrip("+")
    if t in (".nan",):
        return float("nan")
    if t in (".inf", "-.inf"):
        return float("-inf") if t.startswith("-") else float("inf")
    return float(text)


def _expected(tp) -> str:
    return {float: "a number", int: "an integer", bool: "true or false",
            str: "a string"}.get(tp, "a value")
