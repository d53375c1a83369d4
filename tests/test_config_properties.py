"""Property-based tests of the scenario validation (hypothesis): any field of the
scenario set to a value of the wrong type, a non-finite number or an out-of-range
number either ends in a :class:`ConfigError` that names a field and where the value came
from, or gives a scenario that builds and runs.  Nothing else (no traceback from
deep inside Drake or numba, no hang)."""

import dataclasses as dc
import math
import os

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apc_drake.config import ConfigError, dump_scenario, load_scenario
from apc_drake.scenarios.run import check_scenario, run
from conftest import ROOT

PULSE = ROOT / "diagrams" / "free_flight_pulse.yaml"


def _leaves(tree, prefix=()):
    """(path tuple, value) of every scalar or list field of a dumped scenario."""
    for key, value in tree.items():
        path = prefix + (key,)
        if isinstance(value, dict):
            yield from _leaves(value, path)
        else:
            yield path, value


BASE = yaml.safe_load(dump_scenario(load_scenario(PULSE)))
LEAVES = sorted(_leaves(BASE))
assert len(LEAVES) > 80          # every section, including Drake's plant and simulator configs

WRONG_TYPES = st.sampled_from(["text", "", [1, 2], {"a": 1}, None, True, [], [[1.0]]])
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
OUT_OF_RANGE = st.sampled_from([-1.0, 0.0, -1e300, 1e300, 1e-300, -1, 0, 10**12, 0.5, 7])


def _bad_value(draw, current):
    kind = draw(st.sampled_from(["type", "nonfinite", "range", "element", "length"]))
    if kind == "type":
        return draw(WRONG_TYPES)
    if kind == "nonfinite":
        return draw(NON_FINITE)
    if kind == "range" or not isinstance(current, list):
        return draw(OUT_OF_RANGE)
    if kind == "length":
        return current[:-1] if current else [1.0]
    if not current:                              # an empty list: give it a bad element
        return [draw(st.one_of(NON_FINITE, OUT_OF_RANGE, WRONG_TYPES))]
    i = draw(st.integers(0, len(current) - 1))
    out = list(current)
    out[i] = draw(st.one_of(NON_FINITE, OUT_OF_RANGE, WRONG_TYPES))
    return out


@st.composite
def bad_snippets(draw):
    path, current = draw(st.sampled_from(LEAVES))
    value = _bad_value(draw, current)
    tree = value
    for key in reversed(path):
        tree = {key: tree}
    return ".".join(path), yaml.safe_dump(tree, default_flow_style=True).strip()


# The default runs are reproducible (derandomized: 30 examples in the fast tests, 300 in
# the long ones); a longer random search:
# APC_PROPERTY_EXAMPLES=2000 python -m pytest -m slow tests/test_config_properties.py
EXAMPLES = int(os.environ.get("APC_PROPERTY_EXAMPLES", "0"))


def _property(examples):
    return settings(max_examples=EXAMPLES or examples, deadline=None,
                    derandomize=not EXAMPLES, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


@_property(30)
@given(bad_snippets())
def test_any_bad_field_is_a_named_error_or_a_run(case):
    _named_error_or_run(case)


@pytest.mark.slow
@_property(300)
@given(bad_snippets())
def test_any_bad_field_is_a_named_error_or_a_run_long_search(case):
    _named_error_or_run(case)


def _named_error_or_run(case):
    field, snippet = case
    try:
        scenario = load_scenario(PULSE, overrides=[snippet], checks=check_scenario)
    except ConfigError as exc:
        message = str(exc)
        assert exc.path, message                        # a field is named ...
        assert message.startswith(exc.path), message
        # ... the mutated one (or its section or element), or a rule between fields
        # that names it in its message
        blamed = exc.path.split("[")[0]
        assert (blamed == field or field.startswith(blamed + ".")
                or blamed.startswith(field + ".") or field in message), (field, message)
        assert "--set #1" in message, message           # ... and the snippet blamed
        return
    # accepted: it must build and run (briefly: the run length is not under test here)
    sim = dc.replace(scenario.simulation, duration=min(scenario.simulation.duration, 0.05))
    result = run(dc.replace(scenario, simulation=sim), progress=False, plots=False)
    assert result.metrics["sim_time"] == pytest.approx(sim.duration)
    state = result.signals["state"].data
    assert np.all(np.isfinite(state)) or result.metrics["crashed"], (field, snippet)
