"""Monte Carlo studies and sweeps on a real Dask cluster: an embedded LocalCluster with two
workers, and separate `dask scheduler` / `dask worker` processes reached by --scheduler."""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from apc_drake import io as aio
from apc_drake.config import ConfigError, load_scenario
from apc_drake.studies.montecarlo import (bootstrap_interval, deterministic, draw_sample,
                                          rerun_sample, run_montecarlo, sample_seed)
from conftest import ROOT

ROBUST = ROOT / "diagrams" / "robustness.yaml"
SHORT = "{simulation: {duration: 0.6}, external_force: {start: 0.2, end: 0.6}}"


def test_draws_are_reproducible_and_follow_their_distributions():
    base = load_scenario(ROBUST)
    a, da = draw_sample(base, 3)
    b, db = draw_sample(base, 3)
    assert da == db and a.random_seed == b.random_seed == sample_seed(base.random_seed, 3)
    assert draw_sample(base, 4)[1] != da
    draws = [draw_sample(base, k)[1] for k in range(400)]
    mass = np.array([d["mismatch.mass_scale"] for d in draws])
    assert mass.min() >= 0.9 and mass.max() <= 1.1                      # uniform +-10 %
    assert abs(mass.mean() - 1.0) < 0.01 and abs(mass.std() - 0.2 / np.sqrt(12)) < 0.005
    com = np.array([d["mismatch.com_offset[0]"] for d in draws])       # normal, 1 cm
    assert abs(com.std() - 0.01) < 0.0015 and abs(com.mean()) < 0.0015
    latency = np.array([d["sensors.mocap.latency"] for d in draws])
    assert latency.min() >= 0.0 and latency.max() <= 0.01
    tool = np.array([[d[f"mismatch.tool_offset[{i}]"] for i in range(3)] for d in draws])
    assert np.abs(tool).max() <= 0.01 and np.abs(tool).max() > 0.009     # uniform +-1 cm
    # the drawn values are in the sample's scenario; the controllers' robot stays nominal
    s, d = draw_sample(base, 0)
    assert s.mismatch.mass_scale == d["mismatch.mass_scale"]
    assert s.robot == base.robot


def test_a_draw_outside_the_valid_range_names_the_sample():
    """A field without a stated range (com_offset: at most 0.1 m long, a rule of its
    section) is checked on every draw: a 1 m Gaussian breaks it in some sample, and the
    error names the sample and the field."""
    base = load_scenario(ROBUST, overrides=[
        "{uncertainty: {mismatch: {com_offset: !GaussianVector {mean: [0, 0, 0], "
        "stddev: [1.0]}}}}"])
    with pytest.raises(ConfigError, match=r"uncertainty: sample \d+ draws an invalid "
                                          r"scenario: mismatch.com_offset"):
        for k in range(20):
            draw_sample(base, k)


@pytest.mark.parametrize("snippet, message", [
    # a Gaussian can draw anything: refused on a field with a physical range
    ("{uncertainty: {mismatch: {mass_scale: !Gaussian {mean: 1.0, stddev: 0.1}}}}",
     r"^uncertainty.mismatch.mass_scale: mismatch.mass_scale has a physical range "
     r"\[0.2, 5\].*!Gaussian"),
    # a uniform reaching outside the range
    ("{uncertainty: {sensors: {mocap: {latency: !Uniform {min: -0.01, max: 0.01}}}}}",
     r"^uncertainty.sensors.mocap.latency: draws values in \[-0.01, 0.01\], outside"),
    ("{uncertainty: {mismatch: {thrust_scale: !UniformDiscrete {values: [1.0, 6.0]}}}}",
     r"^uncertainty.mismatch.thrust_scale: draws values in \[6, 6\]"),
    ("{uncertainty: {mismatch: {mass_scale: !Uniform {min: 1.1, max: 0.9}}}}",
     r"^uncertainty.mismatch.mass_scale: !Uniform needs min <= max"),
])
def test_a_distribution_that_can_leave_the_range_is_refused_at_load(snippet, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_scenario(ROBUST, overrides=[snippet])
    assert info.value.path.startswith("uncertainty.") and "--set #1" in str(info.value)


def test_a_gaussian_is_allowed_where_the_field_has_no_range_and_a_zero_spread_anywhere():
    s = load_scenario(ROBUST, overrides=[
        "{uncertainty: {mismatch: {mass_scale: !Gaussian {mean: 1.1, stddev: 0.0}}, "
        "wall: {face_x: !Gaussian {mean: 1.0, stddev: 0.001}}}}"])
    _, d = draw_sample(s, 0)
    assert d["mismatch.mass_scale"] == 1.1 and abs(d["wall.face_x"] - 1.0) < 0.01


def test_a_sample_drawn_through_the_yaml_tags_is_drakes_distribution_sampled_directly():
    """The YAML tags are Drake's own distributions: sample k of the scenario equals the
    same schema distributions sampled, in the schema's order, from a RandomGenerator
    with the sample's seed."""
    from pydrake.common import RandomGenerator
    from pydrake.common.schema import Gaussian, GaussianVector, Uniform, UniformDiscrete

    base = load_scenario(ROBUST, overrides=[
        "{uncertainty: {mismatch: {mass_scale: !Uniform {min: 0.9, max: 1.1}, "
        "com_offset: !GaussianVector {mean: [0.0, 0.01, 0.0], stddev: [0.01]}}, "
        "sensors: {ft: {latency: !UniformDiscrete {values: [0.0, 0.001, 0.002]}}}, "
        "wall: {face_x: !Gaussian {mean: 1.0, stddev: 0.002}}}}",
        "{uncertainty: {mismatch: {inertia_scale: null, tool_offset: null, "
        "thrust_scale: null}, sensors: {mocap: {latency: null}}}}"])
    for k in (0, 5):
        _, drawn = draw_sample(base, k)
        g = RandomGenerator(sample_seed(base.random_seed, k))
        mass = Uniform(0.9, 1.1).Sample(g)
        com = GaussianVector[3](mean=[0.0, 0.01, 0.0], stddev=[0.01]).Sample(g)
        latency = UniformDiscrete(values=[0.0, 0.001, 0.002]).Sample(g)
        face = Gaussian(1.0, 0.002).Sample(g)
        assert drawn == {"mismatch.mass_scale": mass, "mismatch.com_offset[0]": com[0],
                         "mismatch.com_offset[1]": com[1], "mismatch.com_offset[2]": com[2],
                         "sensors.ft.latency": latency, "wall.face_x": face}


def test_the_study_scenario_round_trips_with_its_distributions():
    """The base scenario goes to the workers as YAML (dump_scenario): the tags come back
    as the same distributions, so every worker draws what the client drew."""
    from apc_drake.config import describe_distribution, dump_scenario, uncertain_fields

    base = load_scenario(ROOT / "diagrams" / "robustness_wall.yaml")
    again = load_scenario(data=dump_scenario(base))
    assert ([(f, describe_distribution(d)) for f, d in uncertain_fields(again.uncertainty)]
            == [(f, describe_distribution(d)) for f, d in uncertain_fields(base.uncertainty)])
    assert describe_distribution(base.uncertainty.mismatch.mass_scale) == \
        "!Uniform {min: 0.9, max: 1.1}"
    for k in range(3):
        assert draw_sample(again, k)[1] == draw_sample(base, k)[1]


def test_bootstrap_interval_covers_the_median():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 1.0, size=400)
    lo, hi = bootstrap_interval(x)
    assert lo < 3.0 < hi and hi - lo < 0.4


def test_mismatch_reaches_the_plant():
    """A heavier simulated robot (the controllers believe the nominal mass) sags under
    hover thrusts: with no controller the sag follows (1 - 1/1.2) g."""
    from apc_drake.scenarios.run import run

    s = load_scenario(overrides=["{controller: none, simulation: {duration: 0.3}, "
                                 "mismatch: {mass_scale: 1.2}}"])
    z = run(s, progress=False, plots=False).signals["state"].col("p_WE_z")
    sag = 1.0 - z[-1]
    # the body link is 2.78 of the 2.80 kg: total 1.2 * 2.78 + 0.02
    m_true = 1.2 * 2.78 + 0.02
    expected = 0.5 * 9.81 * (1 - 2.8 / m_true) * 0.3 ** 2
    assert sag == pytest.approx(expected, rel=0.05), (sag, expected)


@pytest.mark.slow
def test_montecarlo_on_a_local_cluster_and_sample_rerun(tmp_path):
    """Two paired samples on an embedded LocalCluster with two workers; sample 1 run
    again alone gives the same metrics, bit for bit; the same command again resumes."""
    base = load_scenario(ROBUST, overrides=[SHORT])
    out = tmp_path / "mc"
    rows = run_montecarlo(base, 2, out, jobs=2, progress=False)
    assert len(rows) == 4 and aio.is_complete(out)
    info = json.loads((out / "montecarlo.json").read_text())
    assert info["workers"] == 2 and info["runs"] == 4
    for name in ("summary.md", "summary.csv", "box_e_p.png", "e_p_vs_parameters.png"):
        assert (out / name).is_file(), name
    runs = sorted(p.name for p in (out / "samples").iterdir() if p.name != aio.MANIFEST)
    assert runs == ["00000_pac", "00000_sota", "00001_pac", "00001_sota"]
    for r in runs:                        # metrics and the resolved scenario, no signals
        assert sorted(p.name for p in (out / "samples" / r).iterdir()) == [
            aio.MANIFEST, "COMPLETE", "drawn.json", "metrics.json", "provenance.json",
            "scenario.yaml"]
    assert aio.foreign_content(out, "montecarlo") is None
    again = rerun_sample(base, 1, tmp_path / "rerun")
    for c in ("pac", "sota"):
        stored = json.loads((out / "samples" / f"00001_{c}" / "metrics.json").read_text())
        assert deterministic(json.loads(aio.json_text(again[c]))) == deterministic(stored)
    # PAC and SoTA of a sample flew the same drawn robot
    pac = (out / "samples" / "00001_pac" / "scenario.yaml").read_text()
    sota = (out / "samples" / "00001_sota" / "scenario.yaml").read_text()
    assert pac.replace("controller: pac", "controller: sota") == sota
    # the same study again resumes: every run is complete, none is written again
    stamps = {p: p.stat().st_mtime_ns for p in (out / "samples").glob("*/COMPLETE")}
    assert len(run_montecarlo(base, 2, out, jobs=2, progress=False)) == 4
    assert {p: p.stat().st_mtime_ns for p in (out / "samples").glob("*/COMPLETE")} == stamps


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("dask", path=os.path.dirname(sys.executable)) is None,
                    reason="the dask command is not installed next to this Python")
def test_sweep_on_separate_dask_scheduler_and_worker_processes(tmp_path):
    dask = shutil.which("dask", path=os.path.dirname(sys.executable))
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        time.sleep(2.0)
        procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1",
                                       "--nworkers", "1", "--no-dashboard"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))
        out = tmp_path / "sweep"
        cmd = [sys.executable, "-m", "apc_drake.cli", "sweep",
               str(ROOT / "diagrams" / "free_flight_pulse.yaml"), "--mass-factors", "1",
               "--damping-ratios", "1", "--scheduler", address, "--out", str(out),
               "--set", SHORT]
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert done.returncode == 0, done.stderr
        assert aio.is_complete(out)
        for c in ("pac", "sota"):
            cell = out / f"{c}_m1_z1"
            assert aio.is_complete(cell)
            m = json.loads((cell / "metrics.json").read_text())
            assert not m["crashed"] and m["e_p_rms_window"] is not None
        assert "PAC" in (out / "summary.md").read_text()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_wall_variant_draws_the_tip_and_the_wall_into_the_plant():
    """diagrams/robustness_wall.yaml: the tip stiffness, tip relaxation time, rotor lag
    and wall position are drawn in their stated ranges and reach Drake's plant."""
    from pydrake.systems.framework import DiagramBuilder

    from apc_drake.hexarotor.plant import add_hexarotor_plant

    base = load_scenario(ROOT / "diagrams" / "robustness_wall.yaml")
    draws = [draw_sample(base, k)[1] for k in range(200)]
    k = np.array([d["wall.tip_stiffness"] for d in draws])
    tau = np.array([d["wall.tip_relaxation_time"] for d in draws])
    lag = np.array([d["simulation.rotor_time_constant"] for d in draws])
    assert 1e4 <= k.min() and k.max() <= 3e4 and np.ptp(k) > 1.5e4
    assert 0.001 <= tau.min() and tau.max() <= 0.010
    assert 0.02 <= lag.min() and lag.max() <= 0.06
    s, d = draw_sample(base, 7)
    sim = s.simulation
    hx = add_hexarotor_plant(DiagramBuilder(), s.robot, sim.plant, s.wall,
                             sim.initial_position, sim.initial_yaw_deg)
    inspector = hx.scene_graph.model_inspector()
    (tip,) = hx.plant.GetCollisionGeometriesForBody(hx.tool_tip)
    props = inspector.GetProximityProperties(tip)
    assert props.GetProperty("material", "point_contact_stiffness") == d["wall.tip_stiffness"]
    assert props.GetProperty("material", "relaxation_time") == d["wall.tip_relaxation_time"]
    wall = hx.plant.GetBodyByName("wall")
    assert hx.plant.EvalBodyPoseInWorld(hx.plant.CreateDefaultContext(),
                                        wall).translation()[0] == d["wall.face_x"]


def test_wall_summaries_pair_the_force_std_and_the_contact_losses(tmp_path):
    """A wall study (no force window: e_p is None) is summarized by the steady-force std
    and the contact losses, paired per sample, and plotted by the force std."""
    from apc_drake.studies.montecarlo import summarize, write_summary

    rows = []
    for k in range(12):
        for c, std, losses in (("pac", 0.05 + 0.001 * k, 4), ("sota", 0.30 + 0.01 * k, 9)):
            rows.append({"sample": k, "controller": c, "success": True, "e_p_rms_window": None,
                         "e_v_rms_window": None, "e_p_max_window": None, "force_std": std,
                         "contact_losses": losses, "crashed": False,
                         "wall.face_x": 0.45 + 0.001 * k})
    info = summarize(rows)
    d = info["paired"]["force_std"]
    assert d["samples"] == 12 and d["pac_better_fraction"] == 1.0
    assert d["median"] == pytest.approx(np.median([0.05 + 0.001 * k - 0.30 - 0.01 * k
                                                   for k in range(12)]))
    assert d["ci95"][0] <= d["median"] <= d["ci95"][1]
    assert info["paired"]["contact_losses"]["median"] == -5
    assert "e_p_rms_window" not in info["paired"]
    base = load_scenario(ROOT / "diagrams" / "robustness_wall.yaml")
    write_summary(rows, tmp_path, base, 12, 1.0, 2, {}, None)
    text = (tmp_path / "summary.md").read_text()
    assert "- force_std: -0.29" in text and "box_force_std.png" in text
    assert (tmp_path / "box_force_std.png").is_file()
    assert (tmp_path / "force_std_vs_parameters.png").is_file()
