"""The apc command line."""

import json
import shutil

import pytest
import yaml

from apc_drake.cli import main
from conftest import ROOT


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for command in ("run", "sweep", "diagram", "capacity"):
        assert command in out


def test_run_writes_the_results_folder(tmp_path):
    out = tmp_path / "res"
    code = main(["run", str(ROOT / "diagrams" / "free_flight_pulse.yaml"), "--quiet",
                 "--set", "{simulation: {duration: 0.2}}", "--out", str(out)])
    assert code == 0
    for name in ("scenario.yaml", "signals.npz", "metrics.json", "solve_times.md", "run.png"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("e_p_rms", "e_p_max", "e_v_rms", "e_v_max", "solve_ms_median", "solve_ms_p99",
                "qp_failures", "thrust_saturated_fraction", "realtime_factor"):
        assert key in metrics
    resolved = yaml.safe_load((out / "scenario.yaml").read_text())
    assert resolved["simulation"]["duration"] == 0.2
    assert resolved["controller"] == "pac"
    assert not list(out.glob(".*.tmp"))


def test_bad_key_is_a_clear_error(tmp_path, capsys):
    code = main(["run", str(ROOT / "diagrams" / "hover.yaml"), "--set", "{robot: {mas: 1}}",
                 "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    # the full path, what is wrong, the fields it could have meant, and where it came from
    assert "robot.mas: unknown field" in err, err
    assert "mass" in err.split("known", 1)[1] and "--set #1" in err, err


@pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz 'dot' is not installed")
def test_diagram_writes_svg_naming_blocks(tmp_path):
    out = tmp_path / "loop.svg"
    assert main(["diagram", str(ROOT / "diagrams" / "free_flight_pulse.yaml"), "-o",
                 str(out)]) == 0
    text = out.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    for block in ("controller", "rotor_actuators", "propellers", "plant"):
        assert block in text


def test_diagram_without_dot_still_writes_dot_text(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    out = tmp_path / "loop.svg"
    code = main(["diagram", str(ROOT / "diagrams" / "hover.yaml"), "-o", str(out)])
    assert code == 1
    assert (tmp_path / "loop.dot").read_text().startswith("digraph")
    assert "apt-get install graphviz" in capsys.readouterr().err


def test_metrics_json_is_strict_json(tmp_path):
    """A run without a force window has NaN window metrics: they are written as null."""
    out = tmp_path / "hover"
    assert main(["run", str(ROOT / "diagrams" / "hover.yaml"), "--quiet",
                 "--set", "{simulation: {duration: 0.1}}", "--out", str(out)]) == 0
    text = (out / "metrics.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    metrics = json.loads(text)
    assert metrics["e_p_rms_window"] is None and metrics["solve_ms_median"] is None
