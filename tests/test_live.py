"""``apc live``: the closed loop in Meshcat, driven headless through its sliders."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from pydrake.geometry import Meshcat

import browser
from conftest import ROOT
from apc_drake.config import load_scenario
from apc_drake.robot.live import FORCE_SLIDERS, IMPEDANCE_SLIDERS, run_live

PULSE = ROOT / "diagrams" / "free_flight_pulse.yaml"
NO_PULSE = "{external_force: {enabled: false}}"


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


def test_live_scene_controls_and_results_folder(meshcat, tmp_path):
    scenario = load_scenario(PULSE, overrides=[NO_PULSE])
    out, html = tmp_path / "live", tmp_path / "live.html"
    result = run_live(scenario, meshcat=meshcat, duration=0.3, realtime_rate=0.0,
                      progress=False, out_dir=out, record=html)
    for name in FORCE_SLIDERS + IMPEDANCE_SLIDERS:
        assert name in meshcat.GetSliderNames()
    for name in ("Reset", "Stop", "push -x", "push +x", "push -y", "push +y"):
        assert name in meshcat.GetButtonNames()
    for path in ("live/force", "live/impedance_reference", "live/trace"):
        assert meshcat.HasPath(path), path
    assert result.metrics["sim_time"] == pytest.approx(0.3)
    m = json.loads((out / "metrics.json").read_text())
    assert m["live_stop"] == "duration" and not m["crashed"]
    assert (out / "COMPLETE").is_file() and (out / "signals.npz").is_file()
    assert "<html" in html.read_text().lower()


@pytest.mark.slow
def test_the_force_slider_moves_the_robot_as_the_impedance_says(meshcat):
    """-3 N on the force x slider from t = 1 s: the tool follows the impedance's step
    response (the analytic critically damped one, M = 2.8, D = K = 11.2: x = F/K (1 -
    e^{-2t}(1 + 2t))) to F/K = -0.268 m; the stiffness slider doubled to 22.4 N/m at 7 s
    halves the offset."""
    scenario = load_scenario(PULSE, overrides=[NO_PULSE])
    pushed = {}

    def drive(t, mc):
        if t >= 1.0 and "force" not in pushed:
            mc.SetSliderValue(FORCE_SLIDERS[0], -3.0)
            pushed["force"] = t
        if t >= 7.0 and "stiffness" not in pushed:
            mc.SetSliderValue(IMPEDANCE_SLIDERS[2], 22.4)
            pushed["stiffness"] = t

    result = run_live(scenario, meshcat=meshcat, duration=12.0, realtime_rate=0.0,
                      progress=False, on_step=drive)
    meshcat.SetSliderValue(FORCE_SLIDERS[0], 0.0)
    s, f = result.signals["state"], result.signals["force"]
    assert not result.metrics["crashed"]
    x = s.col("p_WE_x") - s.col("p_WE_x")[0]
    fx = np.interp(s.t, f.t, f.col("f_x"))
    t_on = s.t[np.argmax(fx < -2.9)]          # the input block reads the slider at 50 Hz
    assert pushed["force"] <= t_on <= pushed["force"] + 0.05
    # the step response, analytic
    F, K, w = -3.0, 11.2, 2.0
    window = (s.t > t_on) & (s.t < 6.9)
    tau = s.t[window] - t_on
    ideal = F / K * (1 - np.exp(-w * tau) * (1 + w * tau))
    err = np.abs(x[window] - ideal)
    print(f"\nmax |x - step response| {1e3 * err.max():.2f} mm; offset at 6.9 s "
          f"{x[s.t <= 6.9][-1]:.4f} m (F/K {F / K:.4f}); at 12 s {x[-1]:.4f} m (F/2K "
          f"{F / (2 * K):.4f})")
    assert err.max() < 0.01
    assert x[s.t <= 6.9][-1] == pytest.approx(F / K, rel=0.03)
    assert x[-1] == pytest.approx(F / (2 * K), rel=0.05)
    assert result.metrics["live_final_impedance"]["stiffness"] == pytest.approx(22.4)


@pytest.mark.slow
@pytest.mark.skipif(browser.CHROMIUM is None, reason="Chromium is not installed (.ci/run installs it)")
def test_apc_live_page_renders_in_headless_chromium(tmp_path):
    """``apc live`` as a user starts it; headless Chromium loads its page, the robot
    arrives over Meshcat's websocket and is in the screenshot."""
    port = 7300 + (int(time.time()) % 500)
    p = subprocess.Popen([sys.executable, "-m", "apc_drake.cli", "live", str(PULSE), "--set",
                          NO_PULSE, "--duration", "600", "--port", str(port), "--force=-3,0,0"],
                         cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.perf_counter()
        line = ""
        while "[live] running" not in line:
            line = p.stderr.readline()
            assert line or p.poll() is None, p.communicate()
            assert time.perf_counter() - t0 < 180
        # keep reading its output, so a full pipe never blocks the run
        threading.Thread(target=p.stderr.read, daemon=True).start()
        shot = tmp_path / "live.png"
        meshes = browser.screenshot(f"http://localhost:{port}", shot, timeout=120)
    finally:
        p.terminate()
        p.wait(timeout=60)
    # the robot is drawn: its meshes are in the scene and its red and blue rotors in the
    # picture (Meshcat's empty scene has about 300 such pixels, from its axes; the robot
    # at the default camera about 3000)
    assert meshes >= 10
    assert browser.saturated_pixels(shot) > 1500
    assert p.returncode in (0, 143), p.returncode    # SIGTERM stops it cleanly
