"""`apc grid`: full-factorial studies over scenario fields, on an embedded Dask cluster."""

import json

import pytest

from apc_drake.cli import main
from apc_drake.config import ConfigError, load_scenario
from apc_drake.studies.grid import cell_overrides, cell_scenario, parse_axis, run_grid
from conftest import ROOT

WALL = ROOT / "diagrams" / "wall_push.yaml"


def test_axes_parse_and_combine():
    f, v = parse_axis("simulation.rotor_time_constant: [0.0, 0.03]")
    assert (f, v) == ("simulation.rotor_time_constant", [0.0, 0.03])
    cells = cell_overrides([(f, v), parse_axis("nmpc.weight_attitude: [5e5, 500.0]")])
    assert len(cells) == 4 and {"simulation.rotor_time_constant": 0.03,
                                "nmpc.weight_attitude": 500.0} in cells
    base = load_scenario(WALL)
    from apc_drake.config import dump_scenario
    s = cell_scenario(dump_scenario(base), cells[-1], "sota")
    assert s.simulation.rotor_time_constant == 0.03 and s.nmpc.weight_attitude == 500.0
    assert s.controller == "sota" and s.wall.face_x == base.wall.face_x
    # values that are not numbers show by their place on the axis
    from apc_drake.studies.grid import cell_name
    slow = [[1.0, 0.40, 0.0, 1.0], [4.0, 0.57, 0.0, 1.0]]
    fast = [[1.0, 0.40, 0.0, 1.0], [2.0, 0.57, 0.0, 1.0]]
    axes = [parse_axis("reference.waypoints: %s" % [fast, slow]),
            parse_axis("impedance.stiffness: [[25.0, 25.0, 25.0], [11.2, 11.2, 11.2]]")]
    names = {cell_name(c, axes) for c in cell_overrides(axes)}
    assert names == {f"waypoints={w}__stiffness={k}" for w in ("v1", "v2")
                     for k in ("25.0", "11.2")}


@pytest.mark.parametrize("text, field", [
    ("simulation.rotor_time_constant 0.03", "--axis"),
    ("simulation.rotor_time_constant: 0.03", "simulation.rotor_time_constant"),
    ("simulation.rotor_time_constant: []", "simulation.rotor_time_constant"),
    ("simulation.rotor_time_constant: [0.0, 0.0]", "simulation.rotor_time_constant"),
    ("{a: [1], b: [2]}", "--axis"),
])
def test_a_bad_axis_names_what_is_wrong(text, field):
    with pytest.raises(ConfigError) as info:
        parse_axis(text)
    assert field in str(info.value)


def test_a_bad_value_stops_the_grid_before_any_run(tmp_path, capsys):
    code = main(["grid", str(WALL), "--axis", "simulation.rotor_time_constant: [0.0, -1.0]",
                 "--out", str(tmp_path / "g"), "--quiet"])
    assert code == 2
    assert "simulation.rotor_time_constant" in capsys.readouterr().err
    assert not (tmp_path / "g" / "runs").exists()
    code = main(["grid", str(WALL), "--axis", "wall.no_such_field: [1.0]",
                 "--out", str(tmp_path / "g"), "--quiet"])
    assert code == 2 and "no_such_field" in capsys.readouterr().err


def test_grid_runs_every_cell_for_both_controllers_and_resumes(tmp_path):
    base = load_scenario(WALL, overrides=["{simulation: {duration: 0.2}, estimation: perfect}"])
    axes = [parse_axis("wall.tip_relaxation_time: [0.002, 0.02]")]
    out = tmp_path / "grid"
    rows = run_grid(base, axes, out, jobs=2, progress=False)
    assert len(rows) == 4
    assert {(r["wall.tip_relaxation_time"], r["controller"]) for r in rows} == {
        (0.002, "pac"), (0.002, "sota"), (0.02, "pac"), (0.02, "sota")}
    folder = out / "runs" / "tip_relaxation_time=0.02_sota"
    resolved = load_scenario(folder / "scenario.yaml")
    assert resolved.wall.tip_relaxation_time == 0.02 and resolved.controller == "sota"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["sim_time"] == pytest.approx(0.2) and not metrics["crashed"]
    table = (out / "grid.md").read_text()
    assert "4 of 4 runs" in table and table.count("| pac |") == 2
    stamp = (folder / "metrics.json").stat().st_mtime_ns
    again = run_grid(base, axes, out, jobs=2, progress=False)
    assert (folder / "metrics.json").stat().st_mtime_ns == stamp      # not run again
    assert again == rows
    assert main(["report", str(out)]) == 0
    # the page is the grid's table, stamped with where its runs came from
    page = (out / "report.md").read_text().splitlines()
    grid = (out / "grid.md").read_text().splitlines()
    assert page[0] == grid[0] and page[2].startswith("Produced by apc_drake")
    assert page[3:] == grid[1:]
