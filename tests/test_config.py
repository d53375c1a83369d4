"""Typed scenario loading and validation: every rule names its field."""

from pathlib import Path

import numpy as np
import pytest

from apc_drake.config import (ConfigError, ImpedanceConfig, Scenario, dump_scenario,
                              load_scenario, validate)
from apc_drake.hexarotor.allocation import RobotModel
from apc_drake.hexarotor.model import impedance_diagonals
from apc_drake.scenarios.run import check_scenario
from conftest import DIAGRAMS


def test_defaults_validate_and_round_trip():
    s = validate(Scenario())
    text = dump_scenario(s)
    again = load_scenario(data=text)
    assert dump_scenario(again) == text
    model = RobotModel.from_config(s.robot)
    assert model.thrust_min == pytest.approx(0.3008)
    assert model.thrust_max == pytest.approx(14.2175)


@pytest.mark.parametrize("override, field", [
    ("{robot: {mass: -1.0}}", "robot.mass"),
    ("{robot: {mass: 0.0}}", "robot.mass"),
    ("{robot: {inertia: [0.1, 0.1]}}", "robot.inertia"),
    ("{robot: {inertia: [0.1, -0.1, 0.1]}}", "robot.inertia"),
    ("{robot: {inertia: [0.01, 0.01, 0.5]}}", "robot.inertia"),
    ("{robot: {thrust_rate_limits: [5.0, 25.0]}}", "robot.thrust_rate_limits"),
    ("{robot: {rotor_speed_max: 10.0}}", "robot.rotor_speed_max"),
    ("{robot: {tilt_deg: 75.0}}", "robot.tilt_deg"),
    ("{impedance: {mass: [2.8, 2.8, 0.0]}}", "impedance.mass"),
    ("{impedance: {damping: [1.0, -1.0, 1.0]}}", "impedance.damping"),
    ("{impedance: {stiffness: [1.0, 1.0]}}", "impedance.stiffness"),
    ("{impedance: {mass: [], damping: [], stiffness: [], apparent_mass: 0.0}}",
     "impedance.apparent_mass"),
    ("{nmpc: {horizon: 1.5, num_intervals: 7}}", "nmpc.horizon"),
    ("{nmpc: {num_intervals: 0}}", "nmpc.num_intervals"),
    ("{nmpc: {weight_attitude: -1.0}}", "nmpc.weight_attitude"),
    ("{nmpc: {input_weight: -1.0}}", "nmpc.input_weight"),
    ("{nmpc: {qp_max_iter: 0}}", "nmpc.qp_max_iter"),
    ("{nmpc: {force_model: decaying, force_time_constant: 0.01}}", "nmpc.force_time_constant"),
    ("{sensors: {ft: {deadband_mode: soft}}}", "sensors.ft.deadband_mode"),
    ("{controller: mpc}", "controller"),
    ("{estimation: magic}", "estimation"),
    ("{simulation: {duration: 0.0}}", "simulation.duration"),
    ("{simulation: {plant: {time_step: 0.003}}}", "simulation.plant.time_step"),
    ("{simulation: {plant: {contact_model: hydroelastic}}}", "simulation.plant.contact_model"),
    ("{simulation: {plant: {contact_model: soft}}}", "simulation.plant.contact_model"),
    ("{reference: {waypoints: [[1.0, 0, 0, 1], [0.5, 0, 0, 1]]}}", "reference.waypoints[1]"),
    ("{reference: {waypoints: [[1.0, 0, 0]]}}", "reference.waypoints[0]"),
    ("{external_force: {force: [1.0, .nan, 0.0]}}", "external_force.force"),
    ("{mismatch: {mass_scale: 6.0}}", "mismatch.mass_scale"),
    ("{uncertainty: {mismatch: {thrust_scale: !Uniform {min: 0.1, max: 1.0}}}}",
     "uncertainty.mismatch.thrust_scale"),
    ("{uncertainty: {external_force: {force: !UniformVector {min: [0, 0, 0], "
     "max: [1, .inf, 1]}}}}", "uncertainty.external_force.force"),
])
def test_validation_names_the_field(override, field):
    with pytest.raises(ConfigError) as info:
        load_scenario(overrides=[override])
    assert str(info.value).startswith(field), str(info.value)


def test_thrust_limits_that_cannot_hover():
    # hover needs 4.87 N per rotor; cap the rotor speed so that thrust_max is 3.4 N
    with pytest.raises(ConfigError, match="cannot hover"):
        check_scenario(load_scenario(overrides=["{robot: {rotor_speed_max: 54.0}}"]))
    with pytest.raises(ConfigError, match="cannot hover"):
        check_scenario(load_scenario(overrides=["{robot: {mass: 9.0}}"]))


def test_unknown_key_is_an_error():
    with pytest.raises(ConfigError, match="masss"):
        load_scenario(overrides=["{robot: {masss: 2.0}}"])
    with pytest.raises(ConfigError, match="controler"):
        load_scenario(overrides=["controler: pac"])


def test_overrides_apply_in_order(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("name: x\ncontroller: pac\n")
    s = load_scenario(path, overrides=["controller: sota", "{nmpc: {rate: 100.0}}"])
    assert s.controller == "sota" and s.nmpc.rate == 100.0 and s.name == "x"


def test_impedance_design_eq11():
    imp = ImpedanceConfig.from_design(apparent_mass=2.8, natural_frequency=2.0,
                                      damping_ratio=1.0)
    M, D, K = impedance_diagonals(imp)
    np.testing.assert_allclose(K, 2.8 * 4.0)
    np.testing.assert_allclose(D, 2.0 * 1.0 * np.sqrt(11.2 * 2.8))
    # the paper's base case: M = 2.8, D = K = 11.2 at w_n = 2, zeta = 1
    np.testing.assert_allclose(D, 11.2)


@pytest.mark.parametrize("path", DIAGRAMS, ids=[p.name for p in DIAGRAMS])
def test_every_shipped_yaml_loads(path):
    s = load_scenario(path)
    assert s.name == path.stem


@pytest.mark.parametrize("value", ["true", "'true'", "1"])
def test_estimation_names_its_estimator(value):
    """``estimation`` is a named choice (perfect, ukf): a boolean, the old spelling, or
    a number is refused with the choices."""
    with pytest.raises(ConfigError, match=r"estimation: must be one of perfect, ukf") as exc:
        load_scenario(overrides=[f"{{estimation: {value}}}"])
    assert exc.value.path == "estimation"
    assert load_scenario(overrides=["{estimation: ukf}"]).estimation == "ukf"


def test_dotted_set_keys_name_the_nested_fields():
    """``--set 'simulation.duration: 3.0'`` (the form ``--axis`` takes) is the nested
    mapping it names; an unknown dotted field is an error naming it and the snippet."""
    from apc_drake.config import ConfigError, load_scenario
    wall = Path(__file__).resolve().parents[1] / "diagrams" / "wall_push.yaml"
    dotted = load_scenario(wall, overrides=[
        "simulation.duration: 3.0", "{nmpc.force_model: decaying, controller: sota}"])
    nested = load_scenario(wall, overrides=[
        "{simulation: {duration: 3.0}}", "{nmpc: {force_model: decaying}, controller: sota}"])
    assert dump_scenario(dotted) == dump_scenario(nested)
    assert dotted.simulation.duration == 3.0 and dotted.nmpc.force_model == "decaying"
    with pytest.raises(ConfigError, match=r"simulation\.durations: unknown field.*"
                                          r"--set #1 'simulation\.durations: 1'") as err:
        load_scenario(wall, overrides=["simulation.durations: 1"])
    assert err.value.path == "simulation.durations"
