"""Whole-folder results: a results folder is the old run or the new one, never a mix;
kills during the write phase and interrupted sweeps leave nothing behind."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from apc_drake import io as aio
from apc_drake.analysis.report import write_report
from conftest import ROOT

HOVER = ROOT / "diagrams" / "hover.yaml"
PULSE = ROOT / "diagrams" / "free_flight_pulse.yaml"


def _commit_write(target, files: dict):
    folder = aio.ResultsFolder(target)
    with folder as tmp:
        for name, text in files.items():
            aio.write_text(tmp / name, text)
        folder.commit({"what": "test"})
    return folder


def _siblings(target: Path):
    return sorted(p.name for p in target.parent.iterdir() if p.name != target.name)


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_a_rerun_replaces_the_whole_folder(tmp_path, monkeypatch, umask_022, exchange):
    if not exchange:
        monkeypatch.setattr(aio, "_exchange", lambda a, b: False)
    target = tmp_path / "run"
    _commit_write(target, {"metrics.json": "{}", "fig8.png": "old plot"})
    assert aio.is_complete(target) and (target / "fig8.png").is_file()
    _commit_write(target, {"metrics.json": '{"new": 1}'})
    # no stale file from the first run, the marker lists exactly what is there
    assert sorted(p.name for p in target.iterdir()) == [aio.MANIFEST, "COMPLETE",
                                                        "metrics.json"]
    marker = json.loads((target / "COMPLETE").read_text())
    assert marker["files"] == ["metrics.json"] and marker["what"] == "test"
    assert json.loads((target / "metrics.json").read_text()) == {"new": 1}
    assert _siblings(target) == [".run.lock"]            # no temporary leftovers
    assert aio.foreign_content(target, "run") is None     # the manifest: all apc's
    for p in target.iterdir():                            # readable by others
        assert (p.stat().st_mode & 0o777) == 0o644, (p, oct(p.stat().st_mode))
    assert (target.stat().st_mode & 0o777) == 0o755


def test_a_failed_run_leaves_the_old_folder(tmp_path):
    target = tmp_path / "run"
    _commit_write(target, {"metrics.json": "old"})
    with pytest.raises(RuntimeError):
        with aio.ResultsFolder(target) as tmp:
            aio.write_text(tmp / "metrics.json", "half-written new")
            raise RuntimeError("the simulation failed")
    assert (target / "metrics.json").read_text() == "old" and aio.is_complete(target)
    assert _siblings(target) == [".run.lock"]


def test_a_second_writer_is_refused(tmp_path):
    target = tmp_path / "run"
    with aio.ResultsFolder(target):
        with pytest.raises(aio.OutputError, match="another run is writing"):
            with aio.ResultsFolder(target):
                pass
    with aio.ResultsFolder(target):                 # the lock is released afterwards
        pass


def test_leftovers_of_killed_runs_are_cleaned_and_a_lost_folder_restored(tmp_path):
    target = tmp_path / "run"
    _commit_write(target, {"metrics.json": "old"})
    (tmp_path / ".run.tmp-123-abc").mkdir()               # a killed run's folder
    aio.new_manifest(tmp_path / ".run.tmp-123-abc", "partial")
    (tmp_path / ".run.tmp-123-abc" / "signals.npz").write_text("partial")
    (tmp_path / ".run.tmp-9-user").mkdir()                # the same name, the user's
    (tmp_path / ".run.tmp-9-user" / "notes.txt").write_text("mine")
    with aio.ResultsFolder(target):
        assert len(_siblings(target)) == 3               # its own temporary folder
    assert _siblings(target) == [".run.lock", ".run.tmp-9-user"]
    assert (tmp_path / ".run.tmp-9-user" / "notes.txt").read_text() == "mine"
    import shutil
    shutil.rmtree(tmp_path / ".run.tmp-9-user")
    # killed between the two renames of the fallback path: the target is gone and the
    # old run sits in .run.old-<pid>; the next run puts it back before anything else
    os.rename(target, tmp_path / ".run.old-999")
    with aio.ResultsFolder(target):
        assert (target / "metrics.json").read_text() == "old"
    assert _siblings(target) == [".run.lock"]


def test_report_refuses_an_incomplete_folder(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="COMPLETE"):
        write_report(folder)


# ---------------------------------------------------------------- processes

def _apc(*args):
    return [sys.executable, "-m", "apc_drake.cli", *map(str, args)]


def _env():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("PYTHONPATH", None)
    return env


def _state(target: Path):
    """'old', 'new' or a description of a broken folder."""
    if not aio.is_complete(target):
        return f"incomplete: {sorted(p.name for p in target.iterdir())}"
    marker = json.loads((target / "COMPLETE").read_text())
    names = sorted(p.name for p in target.iterdir() if p.name not in ("COMPLETE",
                                                                       aio.MANIFEST))
    if names != marker["files"]:
        return f"files {names} != marker {marker['files']}"
    duration = json.loads((target / "metrics.json").read_text())["sim_time"]
    scenario = (target / "scenario.yaml").read_text()
    for label, d in (("old", 0.2), ("new", 0.3)):
        if abs(duration - d) < 1e-9 and f"duration: {d}" in scenario:
            return label
    return f"mixed: metrics {duration}, scenario {scenario.count('duration')}"


@pytest.mark.slow
def test_sigkill_during_the_write_phase_leaves_the_old_run_or_the_new(tmp_path):
    """Runs into a folder holding a complete earlier run, each SIGKILLed at a random
    instant of its write phase (after the simulation, while the signals, plots and
    metrics are written and the folder swapped): every time the folder is a complete
    run, the old one or the new one."""
    target = tmp_path / "run"
    old = ["run", HOVER, "--set", "{simulation: {duration: 0.2}}", "--out", target]
    new = ["run", HOVER, "--set", "{simulation: {duration: 0.3}}", "--out", target]
    subprocess.run(_apc(*old), check=True, capture_output=True, env=_env())
    assert _state(target) == "old"
    # a copy of that complete run puts the folder back before each kill (the copy holds
    # the same files, so their hashes in the manifest hold: apc's folder still; running
    # the old run again each time cost a process start-up per kill)
    pristine = tmp_path / "old_copy"
    shutil.copytree(target, pristine)
    # how long the write phase takes: from the "done" line to the exit
    proc = subprocess.Popen(_apc(*new), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True, env=_env())
    for line in proc.stderr:
        if "] done:" in line:
            t_done = time.perf_counter()
            break
    proc.wait()
    write_phase = time.perf_counter() - t_done
    assert proc.returncode == 0 and _state(target) == "new"
    rng = random.Random(7)
    outcomes = []
    for k in range(6):
        # back to the old run, then kill a new one somewhere in its write phase
        shutil.rmtree(target)
        shutil.copytree(pristine, target)
        assert _state(target) == "old"
        proc = subprocess.Popen(_apc(*new), stderr=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, text=True, env=_env())
        for line in proc.stderr:
            if "] done:" in line:
                break
        time.sleep(rng.uniform(0.0, 1.1 * write_phase))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state = _state(target)
        outcomes.append(state)
        assert state in ("old", "new"), (k, state)
        write_report(target)                 # a complete folder is always reportable
    # the next run cleans what the kills left
    subprocess.run(_apc(*new), check=True, capture_output=True, env=_env())
    assert _state(target) == "new"
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".run.")]
    assert [p.name for p in leftovers] == [".run.lock"], leftovers
    print("kill outcomes:", outcomes, f"write phase {write_phase:.2f} s")


def _session_processes(sid: int) -> list[str]:
    """Live (non-zombie) processes of a session, as 'pid stat command'."""
    out = subprocess.run(["ps", "-eo", "pid=,sid=,stat=,args="], capture_output=True,
                         text=True).stdout
    rows = []
    for line in out.splitlines():
        parts = line.split(None, 3)
        if len(parts) >= 3 and parts[1] == str(sid) and not parts[2].startswith("Z"):
            rows.append(line.strip())
    return rows


SWEEP = ["--mass-factors", "1", "--damping-ratios", "0.5,1.5", "--jobs", "2",
         "--set", "{simulation: {duration: 1.5}, external_force: {start: 0.2, end: 1.5}}"]


def _wait_gone(sid, seconds=15.0):
    deadline = time.time() + seconds
    while time.time() < deadline:
        left = _session_processes(sid)
        if not left:
            return []
        time.sleep(0.2)
    return _session_processes(sid)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_an_interrupted_sweep_leaves_no_process_and_resumes(tmp_path, sig):
    out = tmp_path / "sweep"
    proc = subprocess.Popen(_apc("sweep", PULSE, *SWEEP, "--out", out),
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            env=_env(), start_new_session=True)
    # interrupt after the first cell is done (the others are running or queued)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "1/4 runs done" in line:
            break
    proc.send_signal(sig)
    rest = proc.stderr.read()
    code = proc.wait(timeout=60)
    assert code == {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGKILL: -9}[sig], rest
    assert _wait_gone(proc.pid) == []           # workers and the resource tracker ended
    done = sorted(p.name for p in out.iterdir() if aio.is_complete(p))
    assert 1 <= len(done) < 4, done
    assert not aio.is_complete(out)
    if sig != signal.SIGKILL:
        assert "cells missing" in rest and "resume" in rest, rest
        summary = (out / "summary.md").read_text()
        assert "missing" in summary.lower()
    # the same command again: the complete cells are skipped, the rest run
    again = subprocess.run(_apc("sweep", PULSE, *SWEEP, "--out", out), capture_output=True,
                           text=True, env=_env())
    assert again.returncode == 0, again.stderr
    assert f"{len(done)} of 4 cells already complete" in again.stderr, again.stderr
    assert aio.is_complete(out)
    assert sorted(p.name for p in out.iterdir() if aio.is_complete(p)) != done
