"""Every run folder records what produced it, and report pages carry that stamp."""

import importlib.metadata as metadata
import json
import subprocess
import sys

import pytest

from apc_drake.cli import main
from apc_drake.config import load_scenario
from apc_drake.io import is_owned_file
from apc_drake.provenance import provenance, stamp
from apc_drake.scenarios.run import run
from conftest import ROOT

SHORT = "{simulation: {duration: 0.2}}"


def _apc(capsys, *args):
    """``apc ARGS`` in this process: (exit code, stderr)."""
    capsys.readouterr()
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("prov") / "hover"
    run(load_scenario(ROOT / "diagrams" / "hover.yaml", overrides=[SHORT]), out_dir=out,
        progress=False, plots=True)
    return out


def test_the_run_folder_says_which_code_drake_and_machine_made_it(run_folder):
    p = json.loads((run_folder / "provenance.json").read_text())
    assert p["drake"] == metadata.version("drake")
    assert p["python"] == ".".join(map(str, sys.version_info[:3]))
    assert p["cores"] >= 1 and p["cpu"]
    if (ROOT / ".git").exists():
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                              capture_output=True, text=True).stdout.strip()
        assert p["commit"] == head
    assert p == provenance()          # the same process facts, recomputed here


def test_report_pages_are_stamped_and_published_pages_keep_their_figures(run_folder, tmp_path,
                                                                         capsys):
    code, err = _apc(capsys, "report", run_folder)
    assert code == 0, err
    lines = (run_folder / "report.md").read_text().splitlines()
    assert lines[0].startswith("# Run report")
    assert lines[2] == stamp(json.loads((run_folder / "provenance.json").read_text()))
    page = tmp_path / "docs" / "hover.md"
    code, err = _apc(capsys, "report", run_folder, "--page", page)
    assert code == 0, err
    text = page.read_text()
    figures = sorted((tmp_path / "docs" / "hover").glob("*.png"))
    assert figures and all(is_owned_file(f) for f in figures)
    for f in figures:
        assert f"](hover/{f.name})" in text
    assert is_owned_file(page)
    # a page someone edited is never overwritten
    page.write_text(text + "my notes\n")
    code, err = _apc(capsys, "report", run_folder, "--page", page)
    assert code == 2 and err.count("\n") == 1, err
    assert page.read_text().endswith("my notes\n")


def test_stamp_without_a_record():
    assert stamp(None) == "Provenance: not recorded."
    line = stamp({"apc_drake": "0.1.0", "commit": "0123456789abcdef", "dirty": True,
                  "drake": "1.51.1", "python": "3.11.7", "cpu": "CPU", "cores": 2,
                  "platform": "Linux"})
    assert "commit 0123456789 (with uncommitted changes)" in line and "Drake 1.51.1" in line
