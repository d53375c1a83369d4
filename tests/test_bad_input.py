"""A corpus of bad input, as a careless or hostile user gives it: every case must end in
exit 2 with one message that names the field (or file, or folder) and where it came
from, before any simulation starts.  Run in-process through ``apc_drake.cli.main``."""

import os

import pytest

from apc_drake.cli import main
from conftest import ROOT

HOVER = str(ROOT / "diagrams" / "hover.yaml")
PULSE = str(ROOT / "diagrams" / "free_flight_pulse.yaml")

# (--set snippet, text the message must contain).  Every message must also name the
# snippet ("--set"), checked below.
SNIPPETS = [
    # wrong kinds and types
    ("{robot: {mass: heavy}}", "robot.mass"),
    ("{robot: {mass: '2.8'}}", "robot.mass"),
    ("{robot: {mass: null}}", "robot.mass"),
    ("{robot: {mass: [2.8]}}", "robot.mass"),
    ("{robot: {inertia: 0.1}}", "robot.inertia"),
    ("{robot: {inertia: [0.1, 0.1, x]}}", "robot.inertia"),
    ("{robot: {tool_offset: {x: 1}}}", "robot.tool_offset"),
    ("robot: 3", "robot"),
    ("{robot: []}", "robot"),
    ("{impedance: {mass: null}}", "impedance.mass"),
    ("{impedance: {damping_ratio: yes please}}", "impedance.damping_ratio"),
    ("{nmpc: {num_intervals: 15.5}}", "nmpc.num_intervals"),
    ("{nmpc: {num_intervals: '15'}}", "nmpc.num_intervals"),
    ("{nmpc: {qp_max_iter: true}}", "nmpc.qp_max_iter"),
    ("{external_force: {enabled: 1}}", "external_force.enabled"),
    ("{wall: {enabled: maybe}}", "wall.enabled"),
    ("{estimation: 3}", "estimation"),
    ("{controller: [pac]}", "controller"),
    ("{sensors: {imu: {faults: [1, 2]}}}", "sensors.imu.faults"),
    ("{sensors: {mocap: {dropouts: 0.5}}}", "sensors.mocap.dropouts"),
    ("{random_seed: 1.5}", "random_seed"),
    ("{simulation: {plant: {time_step: fast}}}", "simulation.plant.time_step"),
    # unknown fields, at every depth
    ("nonexistent: 1", "nonexistent"),
    ("{robot: {mas: 1}}", "robot.mas"),
    ("{sensors: {ukf: {alfa: 1.0}}}", "sensors.ukf.alfa"),
    ("{simulation: {plant: {timestep: 0.001}}}", "simulation.plant.timestep"),
    ("{simulator: {integrator: rk4}}", "simulator.integrator"),
    ("{wall: {face: 1.0}}", "wall.face"),
    # duplicate keys and syntax
    ("{robot: {mass: 2.8, mass: 3.0}}", "robot.mass"),
    ("{controller: pac, controller: sota}", "controller"),
    ("{robot: {mass: 2.8", "--set"),
    ("", "--set"),
    ("   ", "--set"),
    ("# only a comment", "--set"),
    ("controller:sota", "--set"),
    ("[1, 2, 3]", "--set"),
    # non-finite values everywhere
    ("{robot: {mass: .nan}}", "robot.mass"),
    ("{robot: {arm_length: .inf}}", "robot.arm_length"),
    ("{robot: {tool_offset: [.nan, 0, 0]}}", "robot.tool_offset"),
    ("{impedance: {damping: [11.2, .inf, 11.2]}}", "impedance.damping"),
    ("{impedance: {damping_ratio: .nan}}", "impedance.damping_ratio"),
    ("{nmpc: {horizon: .nan}}", "nmpc.horizon"),
    ("{nmpc: {weight_position: .inf}}", "nmpc.weight_position"),
    ("{nmpc: {input_weight: .nan}}", "nmpc.input_weight"),
    ("{reference: {yaw_deg: .nan}}", "reference.yaw_deg"),
    ("{reference: {waypoints: [[0.0, 0, 0, .nan]]}}", "reference.waypoints"),
    ("{external_force: {start: .nan}}", "external_force.start"),
    ("{external_force: {end: -.inf}}", "external_force.end"),
    ("{wall: {face_x: .nan}}", "wall.face_x"),
    ("{sensors: {imu: {accel_noise_density: .nan}}}", "sensors.imu.accel_noise_density"),
    ("{sensors: {mocap: {position_noise: .inf}}}", "sensors.mocap.position_noise"),
    ("{sensors: {ft: {cutoff: .nan}}}", "sensors.ft.cutoff"),
    ("{sensors: {ukf: {kappa: .nan}}}", "sensors.ukf.kappa"),
    ("{simulation: {initial_position: [.nan, 0, 1]}}", "simulation.initial_position"),
    ("{simulation: {initial_yaw_deg: .inf}}", "simulation.initial_yaw_deg"),
    ("{simulation: {plant: {penetration_allowance: .nan}}}",
     "simulation.plant.penetration_allowance"),
    # out of range
    ("{robot: {mass: -1}}", "robot.mass"),
    ("{robot: {mass: 0}}", "robot.mass"),
    ("{robot: {mass: 40.0}}", "robot.mass"),
    ("{robot: {inertia: [0.1, -0.1, 0.1]}}", "robot.inertia"),
    ("{robot: {tool_offset: [100.0, 0, 0]}}", "robot.tool_offset"),
    ("{robot: {rotor_speed_max: 10.0}}", "robot.rotor_speed_max"),
    ("{robot: {thrust_rate_limits: [5.0, -5.0]}}", "robot.thrust_rate_limits"),
    ("{impedance: {mass: [2.8, 2.8, 0.0]}}", "impedance.mass"),
    ("{impedance: {stiffness: [1.0, -1.0, 1.0]}}", "impedance.stiffness"),
    ("{impedance: {mass: [], damping: [], stiffness: [], apparent_mass: -1}}",
     "impedance.apparent_mass"),
    ("{nmpc: {num_intervals: 1000, horizon: 4.0}}", "nmpc.num_intervals"),
    ("{nmpc: {num_intervals: 0}}", "nmpc.num_intervals"),
    ("{nmpc: {rate: 0}}", "nmpc.rate"),
    ("{nmpc: {qp_max_iter: 0}}", "nmpc.qp_max_iter"),
    ("{nmpc: {qp_max_iter: 1000000000}}", "nmpc.qp_max_iter"),
    ("{nmpc: {force_model: spring}}", "nmpc.force_model"),
    ("{nmpc: {max_consecutive_failures: 0}}", "nmpc.max_consecutive_failures"),
    ("{nmpc: {weight_attitude: -1}}", "nmpc.weight_attitude"),
    ("{reference: {waypoints: [[1.0, 0, 0, 1], [0.5, 0, 0, 1]]}}", "reference.waypoints"),
    ("{external_force: {enabled: true, start: 3.0, end: 1.0}}", "external_force.end"),
    ("{sensors: {imu: {rate: 1e7}}}", "sensors.imu.rate"),
    ("{sensors: {imu: {rate: 0}}}", "sensors.imu.rate"),
    ("{sensors: {imu: {gyro_noise_density: -1}}}", "sensors.imu.gyro_noise_density"),
    ("{sensors: {imu: {faults: [[2.0, 1.0]]}}}", "sensors.imu.faults"),
    ("{sensors: {mocap: {latency: 1e6}}}", "sensors.mocap"),
    ("{sensors: {mocap: {latency: -0.01}}}", "sensors.mocap.latency"),
    ("{sensors: {mocap: {rate: -150}}}", "sensors.mocap.rate"),
    ("{sensors: {mocap: {dropouts: [[3.0]]}}}", "sensors.mocap.dropouts"),
    ("{sensors: {ft: {order: 40}}}", "sensors.ft.order"),
    ("{sensors: {ft: {order: 0}}}", "sensors.ft.order"),
    ("{sensors: {ft: {cutoff: 1000.0}}}", "sensors.ft.cutoff"),
    ("{sensors: {ft: {deadband: -0.2}}}", "sensors.ft.deadband"),
    ("{sensors: {ft: {deadband_mode: soft}}}", "sensors.ft.deadband_mode"),
    ("{sensors: {ft: {tool_mass: -1}}}", "sensors.ft.tool_mass"),
    ("{sensors: {ukf: {alpha: 0}}}", "sensors.ukf.alpha"),
    ("{sensors: {ukf: {kappa: -20}}}", "sensors.ukf.kappa"),
    ("{sensors: {ukf: {beta: 1e300}}}", "sensors.ukf.beta"),
    ("{robot: {rotor_speed_max: 1e300}}", "robot"),
    ("{visualization: {default_illustration_color: {rgba: [1, 2]}}}",
     "visualization.default_illustration_color.rgba"),
    ("{sensors: {ukf: {initial_position_std: 0}}}", "sensors.ukf.initial_position_std"),
    ("{sensors: {ukf: {max_consecutive_rejections: -1}}}",
     "sensors.ukf.max_consecutive_rejections"),
    ("{sensors: {ukf: {imu_outage_accel_density: -1}}}",
     "sensors.ukf.imu_outage_accel_density"),
    ("{random_seed: -1}", "random_seed"),
    ("{random_seed: 99999999999}", "random_seed"),
    ("{name: ../../x}", "name"),
    ("{name: ''}", "name"),
    ("{name: 'a/b'}", "name"),
    ("{controller: mpc}", "controller"),
    ("{estimation: magic}", "estimation"),
    ("{simulation: {duration: 0}}", "simulation.duration"),
    ("{simulation: {duration: -5}}", "simulation.duration"),
    ("{simulation: {duration: 1e9}}", "simulation.duration"),
    ("{simulation: {publish_period: 0}}", "simulation.publish_period"),
    ("{simulation: {plant: {time_step: 0.003}}}", "simulation.plant.time_step"),
    ("{simulation: {plant: {time_step: 0}}}", "simulation.plant.time_step"),
    ("{simulation: {plant: {discrete_contact_approximation: magic}}}",
     "simulation.plant.discrete_contact_approximation"),
    ("{simulator: {integration_scheme: warp}}", "simulator.integration_scheme"),
    ("{simulator: {target_realtime_rate: -1}}", "simulator.target_realtime_rate"),
    ("{simulation: {control_delay: -0.001}}", "simulation.control_delay"),
    ("{sensors: {ft: {latency: 0.0015}}}", "sensors.ft.latency"),
    ("{sensors: {ft: {latency: -0.001}}}", "sensors.ft.latency"),
    ("{wall: {tip_stiffness: -1.0}}", "wall.tip_stiffness"),
    ("{wall: {tip_relaxation_time: 2.0}}", "wall.tip_relaxation_time"),
    ("{wall: {tip_stiffness: .inf}}", "wall.tip_stiffness"),
    ("{simulation: {robot_model: nowhere.sdf}}", "simulation.robot_model"),
    ("{simulation: {robot_model: ''}}", "simulation.robot_model"),
    ("{wall: {enabled: true, face_x: 0.1}}", "wall.face_x"),
    ("{visualization: {publish_period: -1}}", "visualization.publish_period"),
    # the uncertainty section: Drake's typed distributions (!Uniform, !GaussianVector, ...)
    ("{uncertainty: {parameters: []}}", "uncertainty.parameters"),      # the old spelling
    ("{uncertainty: {mismatch: {mass_scal: !Uniform {min: 0.9, max: 1.1}}}}",
     "uncertainty.mismatch.mass_scal"),
    ("{uncertainty: {mismatch: {mass_scale: !Unifrm {min: 0.9, max: 1.1}}}}",
     "uncertainty.mismatch.mass_scale: unknown distribution tag !Unifrm"),
    ("{uncertainty: {mismatch: {com_offset: !Uniform {min: 0, max: 1}}}}",
     "uncertainty.mismatch.com_offset: unknown distribution tag !Uniform"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform {min: 0.9, mx: 1.1}}}}",
     "uncertainty.mismatch.mass_scale.mx"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform {min: 0.9}}}}",
     "uncertainty.mismatch.mass_scale: !Uniform needs max"),
    ("{uncertainty: {mismatch: {mass_scale: {min: 0.9, max: 1.1}}}}",
     "uncertainty.mismatch.mass_scale: a distribution needs its tag"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform 3}}}", "uncertainty.mismatch.mass_scale"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform {min: x, max: 1.1}}}}",
     "uncertainty.mismatch.mass_scale.min"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform {min: .nan, max: 1.1}}}}",
     "uncertainty.mismatch.mass_scale.min"),
    ("{uncertainty: {mismatch: {mass_scale: !Gaussian {mean: 1.0, stddev: 0.1}}}}",
     "uncertainty.mismatch.mass_scale"),
    ("{uncertainty: {mismatch: {inertia_scale: !Uniform {min: 0.1, max: 1.2}}}}",
     "uncertainty.mismatch.inertia_scale"),
    ("{uncertainty: {mismatch: {mass_scale: !Gaussian {mean: 1.0, stddev: -0.1}}}}",
     "uncertainty.mismatch.mass_scale"),
    ("{uncertainty: {mismatch: {tool_offset: !UniformVector {min: [0, 0], max: [1, 1]}}}}",
     "uncertainty.mismatch.tool_offset.min"),
    ("{uncertainty: {mismatch: {com_offset: [0.0, 0.0]}}}", "uncertainty.mismatch.com_offset"),
    ("{uncertainty: {mismatch: {com_offset: !GaussianVector {mean: [0, 0, 0], "
     "stddev: [0.1, 0.1]}}}}", "uncertainty.mismatch.com_offset.stddev"),
    ("{uncertainty: {wall: {tip_stiffness: !UniformDiscrete {values: []}}}}",
     "uncertainty.wall.tip_stiffness"),
    ("{robot: {mass: !Uniform {min: 2.0, max: 3.0}}}", "robot.mass"),  # a tag elsewhere
]


def _ids(cases):
    return [f"{i:03d}" for i in range(len(cases))]


def _run(argv, capsys):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize("snippet, field", SNIPPETS, ids=_ids(SNIPPETS))
def test_bad_snippet_is_exit_2_naming_the_field(snippet, field, tmp_path, capsys):
    out = tmp_path / "out"
    code, err = _run(["run", PULSE, "--set", snippet, "--out", str(out), "--quiet"], capsys)
    assert code == 2, err
    assert field in err and "--set" in err, err
    assert err.startswith("apc: ") and "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert not out.exists()                  # nothing simulated, nothing written


def _files(tmp: "os.PathLike"):
    """(name, text) of bad scenario files and the text each message must contain."""
    return [
        ("syntax.yaml", "robot: {mass: 2.8\n", "line"),
        ("tabs.yaml", "robot:\n\tmass: 2.8\n", "line"),
        ("empty.yaml", "", "empty"),
        ("comment.yaml", "# nothing here\n", "empty"),
        ("list.yaml", "- a\n- b\n", "mapping"),
        ("scalar.yaml", "42\n", "mapping"),
        ("dup.yaml", "name: a\ncontroller: pac\ncontroller: sota\n", "controller"),
        ("nested_dup.yaml", "robot:\n  mass: 2.8\n  mass: 3.0\n", "robot.mass"),
        ("unknown.yaml", "name: a\nrobots: {mass: 2.8}\n", "robots"),
        ("deep_unknown.yaml", "sensors:\n  imu:\n    rates: 500\n", "sensors.imu.rates"),
        ("kind.yaml", "simulation: 5\n", "simulation"),
        ("nan.yaml", "simulation:\n  duration: .nan\n", "simulation.duration"),
        ("string_num.yaml", "nmpc:\n  horizon: '1.5'\n", "nmpc.horizon"),
        ("binary.yaml", "\x00\x01\x02", "binary.yaml"),
        ("name.yaml", "name: ../../escape\n", "name"),
        ("tag.yaml", "uncertainty:\n  mismatch:\n    mass_scale: !Unform {min: 0.9, max: 1}\n",
         "uncertainty.mismatch.mass_scale: unknown distribution tag !Unform"),
        ("dist_key.yaml", "uncertainty:\n  wall:\n    face_x: !Gaussian {mean: 1, std: 0.1}\n",
         "uncertainty.wall.face_x.std"),
    ]


@pytest.mark.parametrize("index", range(17))
def test_bad_scenario_file_is_exit_2_naming_file_and_field(index, tmp_path, capsys):
    name, text, needle = _files(tmp_path)[index]
    path = tmp_path / name
    path.write_text(text)
    code, err = _run(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"], capsys)
    assert code == 2, err
    assert needle in err and name in err, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err


def test_a_bad_distribution_in_a_file_names_its_line(tmp_path, capsys):
    """The uncertainty section's errors name the field and the file's line, from the YAML
    walk (an unknown field, a wrong tag) and from the range check after loading."""
    path = tmp_path / "u.yaml"
    for text, needle in (
            ("name: u\nuncertainty:\n  mismatch:\n    mass_scale: !Uniform {min: 0.9, "
             "max: 1.1}\n    thrust: !Uniform {min: 0.9, max: 1.1}\n",
             "uncertainty.mismatch.thrust: unknown field"),
            ("name: u\nuncertainty:\n  mismatch:\n    mass_scale: !Uniform {min: 0.9, "
             "max: 1.1}\n    thrust_scale: !Uniform {min: 0.1, max: 1.1}\n",
             "uncertainty.mismatch.thrust_scale: draws values in [0.1, 1.1]")):
        path.write_text(text)
        code, err = _run(["montecarlo", str(path), "--samples", "1", "--out",
                          str(tmp_path / "o")], capsys)
        assert code == 2 and needle in err and "u.yaml, line 5" in err, err
        assert not (tmp_path / "o").exists()


def test_bad_value_in_a_file_names_its_line(tmp_path, capsys):
    path = tmp_path / "s.yaml"
    path.write_text("name: s\nrobot:\n  mass: 2.8\n  arm_length: -0.3\n")
    code, err = _run(["run", str(path), "--quiet", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "robot.arm_length" in err and "s.yaml, line 4" in err, err
    # the same value from --set blames the snippet, not the file
    code, err = _run(["run", str(path), "--set", "{robot: {arm_length: -0.2}}", "--quiet",
                      "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "robot.arm_length" in err and "--set #1" in err, err
    assert "s.yaml" not in err.split("robot.arm_length", 1)[1].split("(", 1)[0]


def _paths(tmp):
    """(argv, text the message must contain) for bad scenario, output and report paths."""
    a_file = tmp / "a_file"
    a_file.write_text("x")
    incomplete = tmp / "incomplete"
    incomplete.mkdir()
    (incomplete / "metrics.json").write_text("{}")
    (incomplete / "scenario.yaml").write_text("name: x\n")
    return [
        (["run", str(tmp / "missing.yaml")], "missing.yaml"),
        (["run", str(tmp)], str(tmp)),                                  # a folder
        (["run", HOVER, "--out", str(a_file)], "a_file"),               # --out is a file
        (["run", HOVER, "--out", str(a_file / "sub")], "a_file"),       # under a file
        (["run", HOVER, "--record", ""], "folder"),
        (["run", HOVER, "--record", str(tmp)], str(tmp)),               # record a folder
        (["run", HOVER, "--record", str(a_file / "r.html")], "a_file"),
        (["report", str(tmp / "no_such_run")], "no_such_run"),
        (["report", str(a_file)], "a_file"),
        (["report", str(incomplete)], "apc did not write it"),  # no manifest
        (["sweep", PULSE, "--jobs", "0"], "--jobs"),
        (["sweep", PULSE, "--jobs", "two"], "--jobs"),
        (["sweep", PULSE, "--mass-factors", "1,x"], "--mass-factors"),
        (["sweep", PULSE, "--mass-factors", "-1"], "--mass-factors"),
        (["sweep", PULSE, "--damping-ratios", ""], "--damping-ratios"),
        (["sweep", PULSE, "--damping-ratios", "nan"], "--damping-ratios"),
        (["sweep", PULSE, "--out", str(a_file)], "a_file"),
        (["run", HOVER, "--set"], "--set"),
        (["run"], "scenario"),
        (["frobnicate"], "frobnicate"),
    ]


@pytest.mark.parametrize("index", range(20))
def test_bad_paths_and_options_are_exit_2(index, tmp_path, capsys):
    argv, needle = _paths(tmp_path)[index]
    try:
        code, err = _run(argv + (["--quiet"] if argv[0] == "run" and len(argv) > 1 else []),
                         capsys)
    except SystemExit as exc:                 # argparse's own usage errors
        code, err = exc.code, capsys.readouterr().err.strip()
    assert code == 2, err
    assert needle in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("text", ["robot: {mass: abc}", "robot: 5", "robot: {inertia: 3}",
                                  "robot: {mass: 1.0, mass: 2.0}"])
def test_drakes_loader_alone_does_not_say_which_field(text):
    """Why apc_drake.yamlcheck walks the YAML before Drake's loader: on these inputs the
    loader alone either accepts the text (a duplicate key keeps the last value) or fails
    without naming the field's path and line, while apc's loader names both.  If this
    test fails, Drake's messages have caught up and the matching check can go."""
    from pydrake.common.yaml import yaml_load_typed

    from apc_drake.config import ConfigError, Scenario, load_scenario

    with pytest.raises(ConfigError, match=r"^robot(\.mass|\.inertia)?: .*\(--set #1"):
        load_scenario(overrides=[text])
    try:
        yaml_load_typed(schema=Scenario, data=text)
    except Exception as exc:        # noqa: BLE001 - whatever the loader raises
        message = str(exc)
        assert "robot.mass" not in message and "robot.inertia" not in message
        assert "line" not in message
    else:
        assert "mass: 1.0, mass: 2.0" in text     # accepted silently: the duplicate key
