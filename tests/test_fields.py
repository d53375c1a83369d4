"""The scenario field reference (docs/scenario_fields.md) is generated from the schema."""

import dataclasses as dc

from apc_drake import config
from apc_drake.fields import field_docs, field_reference
from apc_drake.io import is_owned_file
from conftest import ROOT

PAGE = ROOT / "docs" / "scenario_fields.md"


def _config_classes(cls=config.Scenario, seen=None):
    seen = [] if seen is None else seen
    seen.append(cls)
    for f in dc.fields(cls):
        value = getattr(cls(), f.name)
        if dc.is_dataclass(value) and type(value) not in seen:
            _config_classes(type(value), seen)
    return seen


def test_the_checked_in_page_is_what_the_schema_generates():
    """Regenerate with ``apc fields -o docs/scenario_fields.md`` when this fails."""
    text = PAGE.read_text()
    assert is_owned_file(PAGE), "docs/scenario_fields.md was edited by hand"
    assert text.startswith(field_reference()), (
        "docs/scenario_fields.md is out of date: run apc fields -o docs/scenario_fields.md")


def test_every_field_is_on_the_page_with_its_docstring_and_range():
    text = field_reference()
    missing = []
    for cls in _config_classes():
        docs = field_docs(cls)
        for f in dc.fields(cls):
            if dc.is_dataclass(getattr(cls(), f.name)):
                continue
            if not docs.get(f.name):
                missing.append(f"{cls.__name__}.{f.name}")
    assert not missing, f"fields without a docstring: {missing}"
    # a ranged field shows its range, a nested field its full path
    assert "| `robot.mass` | float | 2.8 | [0.05, 200] kg |" in text
    assert "| `sensors.ukf.alpha` |" in text
    assert "| `simulation.plant` | Drake's `MultibodyPlantConfig` |" in text


def test_field_docs_reads_the_string_under_each_field():
    @dc.dataclass
    class Example:
        a: int = 1
        """The first."""
        b: float = 2.0
        c: str = ""
        """The third,
        on two lines."""

    assert field_docs(Example) == {"a": "The first.", "c": "The third,\non two lines."}
