"""The figures of ``apc sweep`` (Fig. 4-6, and their rotational analogues) from real
runs' signals, stored as a sweep stores its cells (one folder per controller and cell,
``signals.npz``)."""

from pathlib import Path

import matplotlib.image
import pytest

from apc_drake.analysis.plots import plot_rotational_sweep_figures, plot_sweep_figures
from apc_drake.analysis.signals import save_signals
from apc_drake.config import load_scenario
from apc_drake.scenarios.run import run

DIAGRAMS = Path(__file__).resolve().parents[1] / "diagrams"
SHORT = ("{simulation: {duration: 0.6}, estimation: perfect, "
         "external_force: {start: 0.1, end: 0.5}}")


def cell_name(controller, factor, ratio):
    return f"{controller}_{factor:g}_{ratio:g}"


def sweep_folder(tmp_path, scenario_file):
    for controller in ("pac", "sota"):
        scenario = load_scenario(DIAGRAMS / scenario_file,
                                 overrides=[SHORT, f"controller: {controller}"])
        result = run(scenario, progress=False, plots=False)
        # the base cell, and (the same signals) the cell of Fig. 6
        for factor, ratio in ((1.0, 1.0), (0.1, 1.5)):
            cell = tmp_path / cell_name(controller, factor, ratio)
            cell.mkdir()
            save_signals(cell / "signals.npz", result.signals)
    return scenario


@pytest.mark.parametrize("scenario_file, names", [
    ("free_flight_pulse.yaml", ["fig4_base.png", "fig5_e_p.png", "fig5_e_v.png",
                                "fig6_thrusts.png"]),
    ("torque_pulse.yaml", ["fig4_rot_base.png", "fig5_e_rot.png", "fig5_e_w.png"])],
    ids=["translational", "rotational"])
def test_sweep_figures_are_drawn_from_the_cells(tmp_path, scenario_file, names):
    base = sweep_folder(tmp_path, scenario_file)
    if scenario_file == "torque_pulse.yaml":
        written = plot_rotational_sweep_figures(tmp_path, (1.0,), (1.0,), cell_name)
    else:
        written = plot_sweep_figures(tmp_path, base, (1.0,), (1.0,), cell_name)
    assert [p.name for p in written] == names
    for path in written:
        image = matplotlib.image.imread(path)
        # drawn: more than the white background and the axes' black
        assert image.shape[0] > 200 and (image[..., :3].std(axis=2) > 0.1).mean() > 1e-4, path
