"""The Fig. 5 impedance sweep: apparent mass x damping ratio, both controllers.

Cells: apparent mass mbar in {0.1, 1, 10} x robot mass, damping ratio zeta in
{0.5, 1, 1.5}, natural frequency 2 rad/s (eq. 11), for PAC and SoTA: 18 runs of the given
scenario, in parallel processes.  Writes into the output folder one results folder per run
(``<controller>_m<mbar factor>_z<zeta>``), ``summary.md`` and ``summary.csv`` (RMS and max
e_p, e_v over the force window per cell and controller, and the % reduction of PAC
against SoTA), and the figures ``fig4_base.png``, ``fig5_e_p.png``, ``fig5_e_v.png``, ``fig6_thrusts.png``.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import dataclasses as dc
import multiprocessing
import sys
import time

import numpy as np
from pathlib import Path

from apc_drake import io as aio
from apc_drake import threads
from apc_drake.analysis.plots import plot_sweep_figures
from apc_drake.config import ImpedanceConfig, Scenario, dump_scenario, load_scenario, validate
from apc_drake.scenarios.run import run

MASS_FACTORS = (0.1, 1.0, 10.0)
DAMPING_RATIOS = (0.5, 1.0, 1.5)
NATURAL_FREQUENCY = 2.0
CONTROLLERS = ("pac", "sota")
METRIC_KEYS = ("e_p_rms_window", "e_p_max_window", "e_v_rms_window", "e_v_max_window",
               "e_p_own_rms_window", "e_v_own_rms_window")


@dc.dataclass(frozen=True)
class Cell:
    controller: str
    mass_factor: float
    damping_ratio: float

    @property
    def name(self) -> str:
        return f"{self.controller}_m{self.mass_factor:g}_z{self.damping_ratio:g}"


def cells() -> list[Cell]:
    return [Cell(c, m, z) for m in MASS_FACTORS for z in DAMPING_RATIOS for c in CONTROLLERS]


def cell_scenario(base: Scenario, cell: Cell) -> Scenario:
    s = copy.deepcopy(base)
    s.controller = cell.controller
    s.name = f"{base.name}_{cell.name}"
    s.impedance = ImpedanceConfig.from_design(cell.mass_factor * base.robot.mass,
                                              NATURAL_FREQUENCY, cell.damping_ratio)
    return validate(s)


def _run_cell(args):
    base_yaml, cell, out = args   # YAML text: Drake's config types do not pickle
    t0 = time.perf_counter()
    base = load_scenario(data=base_yaml)
    result = run(cell_scenario(base, cell), out_dir=out, progress=False)
    return cell, result.metrics, time.perf_counter() - t0


def run_sweep(base: Scenario, out_dir, jobs: int = 2, progress: bool = True) -> dict:
    """Run every cell (``jobs`` processes), write the summary and figures; return
    ``{Cell: metrics}``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    base_yaml = dump_scenario(base)
    todo = [(base_yaml, c, out_dir / c.name) for c in cells()]
    results = {}
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=ctx,
                                initializer=threads.configure_environment) as pool:
        futures = [pool.submit(_run_cell, item) for item in todo]
        for n, future in enumerate(cf.as_completed(futures), 1):
            cell, metrics, wall = future.result()
            results[cell] = metrics
            if progress:
                print(f"[sweep] {n}/{len(todo)} {cell.name}: e_p_rms {metrics['e_p_rms_window']:.4f} m"
                      f" in {wall:.0f} s (elapsed {time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr, flush=True)
    write_summary(results, out_dir, wall_time=time.perf_counter() - t0)
    plot_sweep_figures(out_dir, base, MASS_FACTORS, DAMPING_RATIOS,
                       lambda c, m, z: Cell(c, m, z).name)
    return results


def summary_rows(results: dict) -> list[dict]:
    rows = []
    for m in MASS_FACTORS:
        for z in DAMPING_RATIOS:
            pac = results.get(Cell("pac", m, z))
            sota = results.get(Cell("sota", m, z))
            if pac is None or sota is None:
                continue
            row = {"mass_factor": m, "damping_ratio": z}
            for key in METRIC_KEYS:
                row[f"pac_{key}"] = pac[key]
                row[f"sota_{key}"] = sota[key]
            for key in ("e_p_rms_window", "e_v_rms_window", "e_p_max_window", "e_v_max_window"):
                row[f"reduction_{key}_pct"] = 100.0 * (1.0 - pac[key] / sota[key])
            row["pac_thrust_saturated_fraction"] = pac["thrust_saturated_fraction"]
            row["sota_thrust_saturated_fraction"] = sota["thrust_saturated_fraction"]
            row["pac_rate_saturated_fraction"] = pac["rate_saturated_fraction"]
            row["sota_rate_saturated_fraction"] = sota["rate_saturated_fraction"]
            for who, m_ in (("pac", pac), ("sota", sota)):
                row[f"{who}_qp_failures"] = m_["qp_failures"]
                row[f"{who}_qp_inaccurate"] = m_["qp_inaccurate"]
                row[f"{who}_qp_failed_or_inaccurate_fraction"] = m_[
                    "qp_failed_or_inaccurate_fraction"]
            row["pac_crashed"] = pac["crashed"]
            row["sota_crashed"] = sota["crashed"]
            rows.append(row)
    return rows


def _milli(value) -> str:
    """A length (m) or speed (m/s) in mm or mm/s, three significant digits."""
    if value is None or not np.isfinite(value):
        return "n/a"
    v = 1e3 * value
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def write_summary(results: dict, out_dir: Path, wall_time: float) -> None:
    rows = summary_rows(results)
    if not rows:
        return
    header = list(rows[0].keys())
    csv = [",".join(header)] + [",".join(str(r[h]) for h in header) for r in rows]
    aio.write_text(out_dir / "summary.csv", "\n".join(csv) + "\n")
    md = [f"Impedance sweep (w_n = {NATURAL_FREQUENCY:g} rad/s); errors over the force window "
          f"in mm and mm/s (summary.csv: SI units); wall time {wall_time:.0f} s.", "",
          "| mbar/m | zeta | e_p RMS PAC | e_p RMS SoTA | red. % | e_p max PAC | e_p max SoTA "
          "| e_v RMS PAC | e_v RMS SoTA | red. % | e_v max PAC | e_v max SoTA "
          "| e_p own RMS PAC / SoTA | rate-sat. PAC / SoTA | failed+inaccurate QPs PAC / SoTA "
          "| crashed PAC / SoTA |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        def mm(key):
            return _milli(r[f"pac_{key}"]) + " | " + _milli(r[f"sota_{key}"])
        md.append(
            f"| {r['mass_factor']:g} | {r['damping_ratio']:g} "
            f"| {mm('e_p_rms_window')} | {r['reduction_e_p_rms_window_pct']:.0f} "
            f"| {mm('e_p_max_window')} "
            f"| {mm('e_v_rms_window')} | {r['reduction_e_v_rms_window_pct']:.0f} "
            f"| {mm('e_v_max_window')} "
            f"| {mm('e_p_own_rms_window').replace(' | ', ' / ')} "
            f"| {r['pac_rate_saturated_fraction']:.2f} / {r['sota_rate_saturated_fraction']:.2f} "
            f"| {100 * r['pac_qp_failed_or_inaccurate_fraction']:.2f} % / "
            f"{100 * r['sota_qp_failed_or_inaccurate_fraction']:.2f} % "
            f"| {'yes' if r['pac_crashed'] else 'no'} / {'yes' if r['sota_crashed'] else 'no'} |")
    aio.write_text(out_dir / "summary.md", "\n".join(md) + "\n")
