"""Data safety: a results folder replaces only what apc wrote, every write target and
every input is checked before anything runs, and a lost Dask worker loses no run.

The cases of issue 19 come first (each one failed before the ownership manifest and the
range checks: the user's file was deleted, a traceback came after a whole simulation, or
the value was accepted); then a property test over random folder trees; then two
commands on one target, and a Dask worker killed by signal in the middle of a study."""

import contextlib
import io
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
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apc_drake import io as aio
from apc_drake.cli import main
from conftest import ROOT

HOVER = str(ROOT / "diagrams" / "hover.yaml")
PULSE = str(ROOT / "diagrams" / "free_flight_pulse.yaml")
WALL = str(ROOT / "diagrams" / "wall_push.yaml")
ROBUST = str(ROOT / "diagrams" / "robustness.yaml")
SHORT = "{simulation: {duration: 0.02}}"


def _apc(argv, cwd=None) -> tuple[int, str]:
    """``apc ARGV`` in this process (cwd ``cwd``): (exit code, stderr)."""
    err = io.StringIO()
    old = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as exc:                   # argparse usage errors
                code = exc.code
    finally:
        os.chdir(old)
    return code, err.getvalue()


def _snapshot(root: Path) -> dict:
    """Every file under ``root``: relative path -> bytes."""
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


def _assert_refused(code, err, *needles):
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err


# ------------------------------------------------------------ the cases

def test_a_folder_of_user_files_is_refused_before_the_run(tmp_path):
    important = tmp_path / "important"
    important.mkdir()
    (important / "thesis.tex").write_text("text")
    t0 = time.perf_counter()
    code, err = _apc(["run", HOVER, "--out", important])      # no --quiet: no progress
    _assert_refused(code, err, str(important), "thesis.tex")
    assert (important / "thesis.tex").read_text() == "text"
    assert sorted(p.name for p in important.iterdir()) == ["thesis.tex"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["important"]   # no lock either
    assert time.perf_counter() - t0 < 60                      # refused, not simulated


@pytest.mark.parametrize("target", [".", "..", "~", "/", "ROOT"])
def test_the_current_folder_its_ancestors_home_root_and_the_repository_are_refused(
        tmp_path, target):
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "mine.txt").write_text("keep")
    out = {"ROOT": str(ROOT), "~": str(Path.home())}.get(target, target)
    before = _snapshot(cwd)
    code, err = _apc(["run", HOVER, "--out", out], cwd=cwd)
    _assert_refused(code, err, "refusing")
    assert _snapshot(cwd) == before


def test_a_sweep_into_a_folder_of_user_data_is_refused(tmp_path):
    data = tmp_path / "data"
    (data / "raw").mkdir(parents=True)
    (data / "raw" / "flight1.csv").write_text("t,x\n0,1\n")
    (data / "notes.md").write_text("# mine")
    before = _snapshot(data)
    for argv in (["sweep", PULSE, "--out", data],
                 ["montecarlo", ROBUST, "--samples", "1", "--out", data],
                 ["grid", WALL, "--axis", "wall.face_x: [1.0]", "--out", data],
                 ["montecarlo", ROBUST, "--samples", "1", "--sample", "0", "--out", data]):
        code, err = _apc(argv)
        _assert_refused(code, err, str(data))
        assert _snapshot(data) == before, argv
        assert sorted(p.name for p in data.iterdir()) == ["notes.md", "raw"]


@pytest.mark.parametrize("snippet, field", [
    ("{external_force: {enabled: true, start: -5.0, end: -1.0}}", "external_force.start"),
    ("{impedance: {mass: [], damping: [], stiffness: [], apparent_mass: 1.0e-300}}",
     "impedance.apparent_mass"),
    ("{impedance: {mass: [1.0e-300, 2.8, 2.8]}}", "impedance.mass"),
    ("{robot: {mass: 1.0e-300}}", "robot.mass"),
    ("{robot: {thrust_rate_limits: [-1.0e-300, 25.0]}}", "robot.thrust_rate_limits"),
    ("{sensors: {imu: {gyro_noise_density: 1.0e+6}}}", "sensors.imu.gyro_noise_density"),
    ("{sensors: {mocap: {dropouts: [[-1.0, 2.0]]}}}", "sensors.mocap.dropouts"),
    ("{sensors: {imu: {faults: [[-1.0, 2.0]]}}}", "sensors.imu.faults"),
    ("{reference: {waypoints: [[-1.0, 0.4, 0.0, 1.0]]}}", "reference.waypoints"),
    ("{wall: {tip_stiffness: 1.0e-300}}", "wall.tip_stiffness"),
])
def test_values_the_loop_cannot_use_are_configuration_errors(snippet, field, tmp_path):
    code, err = _apc(["run", PULSE, "--set", snippet, "--out", tmp_path / "r"])
    _assert_refused(code, err, "configuration error", field, "--set #1")
    assert not (tmp_path / "r").exists()


def test_every_physical_range_is_documented_with_its_field():
    from apc_drake.config import RobotConfig, ImpedanceConfig, ImuConfig, field_range

    assert field_range(RobotConfig, "mass")["range"] == (0.05, 200.0)
    assert field_range(ImpedanceConfig, "apparent_mass")["unit"] == "kg"
    assert field_range(ImuConfig, "faults") is None


def test_a_window_after_the_end_of_a_shortened_run_is_a_warning(tmp_path):
    from apc_drake.config import load_scenario, scenario_warnings

    s = load_scenario(PULSE, overrides=["{simulation: {duration: 0.5}}"])
    assert any(w.startswith("external_force: the pulse starts at 5 s") for w in
               scenario_warnings(s))
    assert scenario_warnings(load_scenario(PULSE)) == []


def test_apc_replaces_its_own_run_folder_but_not_one_a_user_changed(tmp_path):
    out = tmp_path / "run"
    assert _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])[0] == 0
    assert aio.foreign_content(out, "run") is None
    assert _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])[0] == 0  # replaced
    (out / "my_notes.txt").write_text("mine")                 # a user's file inside
    code, err = _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])
    _assert_refused(code, err, "my_notes.txt")
    assert (out / "my_notes.txt").read_text() == "mine"
    (out / "my_notes.txt").unlink()
    (out / "metrics.json").write_text("{}")                   # an apc file, edited
    code, err = _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])
    _assert_refused(code, err, "metrics.json", "changed")
    assert (out / "metrics.json").read_text() == "{}"
    # a user's file that merely has the manifest's name is no manifest
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / aio.MANIFEST).write_text('{"writer": "someone"}')
    code, err = _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", fake])
    _assert_refused(code, err, "no apc manifest")
    # a study folder is never replaced by a run, nor a run folder resumed by a study
    code, err = _apc(["grid", WALL, "--axis", "wall.face_x: [1.0]", "--out", out])
    _assert_refused(code, err, "apc run folder")


def test_report_writes_into_apc_folders_only_and_keeps_them_apcs(tmp_path):
    out = tmp_path / "run"
    assert _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])[0] == 0
    assert _apc(["report", out])[0] == 0
    assert (out / "report.md").is_file() and aio.foreign_content(out, "run") is None
    assert _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", out])[0] == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metrics.json").write_text("{}")
    (mine / aio.COMPLETE_MARKER).write_text("{}")             # names a user could have
    code, err = _apc(["report", mine])
    _assert_refused(code, err, "apc did not write it")
    assert sorted(p.name for p in mine.iterdir()) == [aio.COMPLETE_MARKER, "metrics.json"]


@pytest.mark.parametrize("name", ["loop.svg", "loop.dot", "loop.png"])
def test_single_output_files_replace_only_their_own(tmp_path, name):
    target = tmp_path / name
    target.write_text("the user's drawing")
    code, err = _apc(["diagram", HOVER, "-o", target])
    _assert_refused(code, err, name, "apc did not write it")
    assert target.read_text() == "the user's drawing"
    data = b"<svg/>\n" if name != "loop.png" else _tiny_png()
    target.unlink()
    aio.write_owned_file(target, data)
    assert aio.is_owned_file(target)
    aio.write_owned_file(target, data)                    # its own: replaced
    raw = target.read_bytes()
    target.write_bytes(raw[:-3] + b"xx\n" if name != "loop.png" else raw + b"\0")
    assert not aio.is_owned_file(target)                  # changed since: the user's now
    code, err = _apc(["run", HOVER, "--quiet", "--set", SHORT, "--record",
                      tmp_path / "wall.txt"])
    _assert_refused(code, err, ".html")


def _tiny_png() -> bytes:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig = plt.figure(figsize=(0.2, 0.2))
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


# ------------------------------------------------------------ random folder trees

NAMES = ["results", "data", "run", "runs", "samples", "notes.md", "metrics.json",
         "COMPLETE", "scenario.yaml", aio.MANIFEST, ".lock", ".run.lock", "x.html",
         "loop.svg", "report.md", ".run.tmp-1-ab", "signals.npz"]


@st.composite
def trees(draw):
    """A sandbox: user files at random relative paths (names apc also uses among them),
    and maybe a real apc run folder, maybe with a user file put inside it."""
    files = draw(st.lists(st.tuples(st.lists(st.sampled_from(NAMES), min_size=1, max_size=3),
                                    st.binary(min_size=0, max_size=40)),
                          min_size=0, max_size=8))
    apc_folder = draw(st.sampled_from([None, "results/old", "old", "data/old"]))
    intruder = draw(st.booleans())
    return files, apc_folder, intruder


COMMANDS = ["run", "run_record", "diagram", "report", "compare", "sweep", "montecarlo",
            "grid", "rerun"]


def _argv(command, target: Path, wall_run: Path):
    if command == "run":
        return ["run", HOVER, "--quiet", "--set", SHORT, "--out", target]
    if command == "run_record":
        return ["run", HOVER, "--quiet", "--set", SHORT, "--record",
                target.with_suffix(".html"), "--out", target.parent / "rec_run_new"]
    if command == "diagram":
        return ["diagram", HOVER, "-o", target.with_suffix(".dot")]
    if command == "report":
        return ["report", target]
    if command == "compare":
        return ["compare", wall_run, "--out", target]
    dask = ["--jobs", "1", "--recycle-after", "0", "--quiet"]
    if command == "sweep":
        return ["sweep", PULSE, "--set", "{estimation: perfect, simulation: {duration: 0.02}}",
                "--mass-factors", "1", "--damping-ratios", "1", "--out", target, *dask]
    if command == "montecarlo":
        return ["montecarlo", ROBUST, "--set", "{estimation: perfect, simulation: "
                "{duration: 0.02}}", "--samples", "1", "--out", target, *dask]
    if command == "grid":
        return ["grid", WALL, "--set", "{estimation: perfect, simulation: {duration: 0.02}}",
                "--axis", "wall.face_x: [1.0]", "--controllers", "pac", "--out", target,
                *dask]
    return ["montecarlo", ROBUST, "--set", "{estimation: perfect, simulation: "
            "{duration: 0.02}}", "--samples", "1", "--sample", "0", "--out", target]


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """A real apc run folder and a real wall run with signals (for compare)."""
    base = tmp_path_factory.mktemp("seeds")
    assert _apc(["run", HOVER, "--quiet", "--set", SHORT, "--out", base / "run"])[0] == 0
    assert _apc(["run", WALL, "--quiet", "--set", "{estimation: perfect, simulation: "
                 "{duration: 0.05}}", "--out", base / "wall"])[0] == 0
    return base


TRIED = {"accepted": {}, "refused": {}}
RAN = set()
"""The commands whose property-test cases ran in this process."""


# (the xdist group keeps the cases and their check on one worker with ``--dist
# loadgroup``, as .ci/run spreads the long tests)
@pytest.mark.slow
@pytest.mark.xdist_group("write_targets")
@pytest.mark.parametrize("command", COMMANDS)
@settings(max_examples=int(os.environ.get("APC_SAFETY_EXAMPLES", "4")), deadline=None,
          derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(tree=trees(), pick=st.integers(0, 10**6), fresh=st.booleans())
def test_no_command_removes_or_changes_a_file_apc_did_not_write(seeds, tmp_path, tree,
                                                                  command, pick, fresh):
    files, apc_folder, intruder = tree
    RAN.add(command)
    sandbox = Path(tmp_path) / f"sandbox-{random.getrandbits(32):08x}"
    sandbox.mkdir()
    try:
        for parts, data in files:
            path = sandbox.joinpath(*parts)
            if any(p.exists() and not p.is_dir() for p in [*path.parents][:-1]
                   if sandbox in p.parents or p == sandbox) or path.is_dir():
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            if not path.exists():
                path.write_bytes(data)
        if apc_folder is not None and not (sandbox / apc_folder).exists() and all(
                not p.is_file() for p in (sandbox / apc_folder).parents):
            shutil.copytree(seeds / "run", sandbox / apc_folder)
            (sandbox / apc_folder / "report.md").unlink(missing_ok=True)
        user = {k: v for k, v in _snapshot(sandbox).items()
                if apc_folder is None or not k.startswith(apc_folder + "/")}
        if apc_folder is not None and intruder and (sandbox / apc_folder).is_dir():
            (sandbox / apc_folder / "mine.txt").write_text("a user's file")
            user[f"{apc_folder}/mine.txt"] = b"a user's file"
        places = [sandbox, *sorted(p for p in sandbox.rglob("*"))]
        target = places[pick % len(places)]
        if fresh:
            target = (target if target.is_dir() else target.parent) / "new_out"
        code, err = _apc(_argv(command, target, seeds / "wall"), cwd=sandbox)
        after = _snapshot(sandbox)
        for name, data in user.items():
            assert after.get(name) == data, (command, target, name, err)
        outcome = "refused" if code == 2 else "accepted"
        TRIED[outcome][command] = TRIED[outcome].get(command, 0) + 1
        if code == 2:
            _assert_refused(code, err)
        else:
            assert code == 0, (command, target, err)
    finally:
        shutil.rmtree(sandbox, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.xdist_group("write_targets")
def test_the_property_test_tried_both_outcomes():
    """Runs after the property test (same module, file order, the same process): it
    reached both outcomes for the folder-writing commands; the counts are printed for
    the closing note."""
    if RAN != set(COMMANDS):
        if os.environ.get("APC_CI"):
            pytest.fail("in CI the property test's cases must all run in this process (its "
                        f"xdist group with --dist loadgroup); ran here: {sorted(RAN)}")
        pytest.skip("the property test's cases did not all run in this process (not "
                    "selected, or spread over pytest-xdist workers without --dist loadgroup)")
    print(f"\nwrite targets tried: {json.dumps(TRIED, sort_keys=True)}")
    assert sum(TRIED["refused"].values()) >= 8 and sum(TRIED["accepted"].values()) >= 8
    assert set(TRIED["refused"]) | set(TRIED["accepted"]) == set(COMMANDS)


# ------------------------------------------------------------ processes

def _env():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("PYTHONPATH", None)
    return env


def _cli(*args):
    return [sys.executable, "-m", "apc_drake.cli", *map(str, args)]


@pytest.mark.slow
def test_two_commands_on_one_target_at_once(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    target = tmp_path / "run"
    argv = _cli("run", HOVER, "--quiet", "--set", "{simulation: {duration: 1.0}}",
                "--out", target)
    procs = [subprocess.Popen(argv, env=_env(), stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(c for c, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    for code, err in results:
        if code == 2:
            assert "another run is writing" in err and len(err.strip().splitlines()) == 1
    assert aio.foreign_content(target, "run") is None and aio.is_complete(target)
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".run.lock", "keep.txt", "run"]


def _deterministic_runs(folder: Path) -> dict:
    from apc_drake.studies.montecarlo import deterministic

    out = {}
    for run in sorted((folder / "samples").iterdir()):
        if run.name.startswith("."):
            continue
        assert aio.foreign_content(run, "run") is None, run
        out[run.name] = deterministic(json.loads((run / "metrics.json").read_text()))
    return out


@pytest.mark.slow
def test_a_killed_dask_worker_loses_no_run(tmp_path):
    """A real ``dask scheduler`` and two ``dask worker`` processes; one worker is killed
    with SIGKILL while it runs a study's run.  Its run is rescheduled on the other, the
    study completes, every run folder is written once and whole, and the metrics are
    those of the same study run undisturbed."""
    import psutil

    study = ["{estimation: perfect, simulation: {duration: 0.8}, "
             "external_force: {start: 0.2, end: 0.8}}"]
    sfile = tmp_path / "scheduler.json"
    env = _env()
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--scheduler-file", sfile, "--port", "0", "--host",
                               "127.0.0.1", "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(600):
            if sfile.is_file() and json.loads(sfile.read_text() or "{}").get("address"):
                break
            time.sleep(0.1)
        address = json.loads(sfile.read_text())["address"]
        workers = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker",
                                     "--scheduler-file", sfile, "--nthreads", "1",
                                     "--no-nanny", "--host", "127.0.0.1", "--no-dashboard"],
                                    env=env, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL) for _ in range(2)]
        procs += workers
        client = subprocess.Popen(_cli("montecarlo", ROBUST, "--samples", "2", "--set",
                                       study[0], "--scheduler", address, "--out",
                                       tmp_path / "mc"), env=env, stderr=subprocess.PIPE,
                                  text=True)
        procs.append(client)
        victim = None
        for _ in range(3000):                  # until a worker has a run process
            for w in workers:
                kids = psutil.Process(w.pid).children(recursive=True)
                if any("apc_drake.studies.runner" in " ".join(k.cmdline()) for k in kids):
                    victim = w
                    break
            if victim is not None or client.poll() is not None:
                break
            time.sleep(0.05)
        assert victim is not None, "no worker started a run"
        time.sleep(0.5)                         # inside the run
        kids = psutil.Process(victim.pid).children(recursive=True)
        assert any("apc_drake.studies.runner" in " ".join(k.cmdline()) for k in kids)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=30)
        code = client.wait(timeout=600)
        err = client.stderr.read()
        assert code == 0, err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    disturbed = _deterministic_runs(tmp_path / "mc")
    assert len(disturbed) == 4
    assert aio.foreign_content(tmp_path / "mc", "montecarlo") is None
    assert not [p for p in (tmp_path / "mc" / "samples").iterdir() if p.name.startswith(".")
                and not p.name.endswith(".lock") and p.name != aio.MANIFEST]
    summary = json.loads((tmp_path / "mc" / "montecarlo.json").read_text())
    # undisturbed: the same study in this machine's local cluster
    from apc_drake.config import load_scenario
    from apc_drake.studies.montecarlo import run_montecarlo

    run_montecarlo(load_scenario(ROBUST, overrides=study), 2, tmp_path / "calm", jobs=2,
                   progress=False)
    assert disturbed == _deterministic_runs(tmp_path / "calm")
    assert summary["samples"] == 2


@pytest.mark.parametrize("argv", [
    ["station", PULSE, "--quiet", "--out"],
    ["controller", PULSE, "--quiet", "--out"],
    ["live", PULSE, "--quiet", "--duration", "0.1", "--out"],
    ["live", PULSE, "--quiet", "--duration", "0.1", "--record"],
], ids=["station", "controller", "live_out", "live_record"])
def test_the_robot_interface_commands_refuse_user_folders_too(tmp_path, argv):
    """apc station, apc controller and apc live write results folders like apc run:
    a folder (or file) of the user's is refused with exit 2 before anything starts."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "flight.csv").write_text("t,x\n")
    target = data if argv[-1] == "--out" else tmp_path / "mine.html"
    if argv[-1] == "--record":
        target.write_text("<html>the user's page</html>")
    before = _snapshot(tmp_path)
    code, err = _apc(argv + [target])
    _assert_refused(code, err, str(target))
    assert _snapshot(tmp_path) == before
