"""The Fig. 5 impedance sweep: apparent mass x damping ratio, both controllers.

Cells: apparent mass mbar in {0.1, 1, 10} x robot mass, damping ratio zeta in
{0.5, 1, 1.5}, natural frequency 2 rad/s (eq. 11), for PAC and SoTA: 18 runs of the given
scenario, on Dask (local worker processes or a cluster).  Writes into the output folder one results folder per run
(``<controller>_m<mbar factor>_z<zeta>``), ``summary.md`` and ``summary.csv`` (RMS and max
e_p, e_v over the force window per cell and controller, and the % reduction of PAC
against SoTA), and the figures ``fig4_base.png``, ``fig5_e_p.png``, ``fig5_e_v.png``, ``fig6_thrusts.png``.

``field="rotational"`` sweeps the rotational impedance instead (``impedance.rotational``,
see ``diagrams/torque_pulse.yaml``): apparent inertia Jbar in {0.1, 1, 10} x the base
scenario's (the mean of its Jbar diagonal) x the same damping ratios, the same natural
frequency, the translational impedance as the base has it.  Cells
``<controller>_J<factor>_z<zeta>``; the errors are e_rot (rad) and e_w (rad/s) (mrad and
mrad/s in ``summary.md``); figures ``fig4_rot_base.png``, ``fig5_e_rot.png``,
``fig5_e_w.png``.
"""

from __future__ import annotations

import copy
import dataclasses as dc

import numpy as np
from pathlib import Path

from apc_drake import io as aio
from apc_drake.analysis.plots import plot_rotational_sweep_figures, plot_sweep_figures
from apc_drake.config import (FEEDBACK_CONTROLLERS, ConfigError, ImpedanceConfig,
                              RotationalImpedanceConfig, Scenario, dump_scenario,
                              load_scenario, validate)
from apc_drake.scenarios.run import run_to_files
from apc_drake.studies.runner import RECYCLE_AFTER
from apc_drake.studies.study import RunItem, Study, run_study

MASS_FACTORS = (0.1, 1.0, 10.0)
DAMPING_RATIOS = (0.5, 1.0, 1.5)
NATURAL_FREQUENCY = 2.0
CONTROLLERS = FEEDBACK_CONTROLLERS

@dc.dataclass(frozen=True)
class SweepField:
    """What a sweep varies and reports: the impedance (``translational``, eq. 11, or
    ``rotational``), the cell-name letter of its factor, the two errors (their metric
    prefixes) and the label of the factor in the table."""

    name: str
    letter: str
    errors: tuple
    factor_label: str


FIELDS = {"translational": SweepField("translational", "m", ("e_p", "e_v"), "mbar/m"),
          "rotational": SweepField("rotational", "J", ("e_rot", "e_w"), "Jbar/base")}
"""The sweeps ``apc sweep --field`` offers."""


def metric_keys(field: SweepField) -> tuple:
    a, b = field.errors
    return (f"{a}_rms_window", f"{a}_max_window", f"{b}_rms_window", f"{b}_max_window",
            f"{a}_own_rms_window", f"{b}_own_rms_window")


METRIC_KEYS = metric_keys(FIELDS["translational"])


def _field(field) -> SweepField:
    if isinstance(field, SweepField):
        return field
    if field not in FIELDS:
        raise ConfigError(f"field: must be one of {', '.join(FIELDS)}, got {field!r}",
                          "field")
    return FIELDS[field]


@dc.dataclass(frozen=True)
class Cell:
    controller: str
    mass_factor: float
    damping_ratio: float
    field: str = "translational"

    @property
    def name(self) -> str:
        return (f"{self.controller}_{FIELDS[self.field].letter}{self.mass_factor:g}"
                f"_z{self.damping_ratio:g}")


def cells(mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS,
          field: str = "translational") -> list[Cell]:
    return [Cell(c, m, z, field) for m in mass_factors for z in damping_ratios
            for c in CONTROLLERS]


def base_rotational_inertia(base: Scenario) -> float:
    """The base scenario's rotational apparent inertia (the mean of its Jbar diagonal)."""
    return float(np.mean(base.impedance.rotational.diagonals()[0]))


def cell_scenario(base: Scenario, cell: Cell) -> Scenario:
    s = copy.deepcopy(base)
    s.controller = cell.controller
    s.name = f"{base.name}_{cell.name}"
    if cell.field == "rotational":
        if not base.impedance.rotational.enabled:
            raise ConfigError("impedance.rotational.enabled: the rotational sweep needs a "
                              "scenario with the rotational impedance on (see "
                              "diagrams/torque_pulse.yaml)", "impedance.rotational.enabled")
        s.impedance.rotational = RotationalImpedanceConfig.from_design(
            cell.mass_factor * base_rotational_inertia(base), NATURAL_FREQUENCY,
            cell.damping_ratio)
    else:
        s.impedance = dc.replace(ImpedanceConfig.from_design(
            cell.mass_factor * base.robot.mass, NATURAL_FREQUENCY, cell.damping_ratio),
            rotational=copy.deepcopy(base.impedance.rotational))
    return validate(s)


def _run_cell(args):
    """On a Dask worker: one cell, returned as (metrics, files of its folder)."""
    base_yaml, cell = args     # YAML text: Drake's config types do not pickle
    return run_to_files(cell_scenario(load_scenario(data=base_yaml), cell))


def sweep_items(base: Scenario, mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS,
                field: str = "translational") -> list[RunItem]:
    """One run item per cell (key: the :class:`Cell`), each scenario validated.  What a
    cell changes in the base scenario is :func:`cell_scenario`'s business alone."""
    base_yaml = dump_scenario(base)
    return [RunItem(key=c, folder=c.name, scenario_yaml=dump_scenario(cell_scenario(base, c)),
                    task=(base_yaml, c), manifest={"scenario": base.name, "cell": c.name})
            for c in cells(mass_factors, damping_ratios, field)]


def run_sweep(base: Scenario, out_dir, jobs: int = 2, progress: bool = True,
              mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS,
              scheduler: str | None = None, recycle_after: int = RECYCLE_AFTER,
              field: str = "translational") -> dict:
    """Run every cell on Dask (:class:`apc_drake.studies.runner.DaskRunner`: ``jobs``
    local worker processes, or the cluster at ``scheduler``), write each cell's folder
    as it arrives, then the summary and figures; return ``{Cell: metrics}``.

    Resumable: a cell whose folder is complete and holds the same resolved scenario is
    not run again.  SIGINT or SIGTERM cancels the queued cells, ends the local workers
    (they also die with this process), writes a partial summary that lists the missing
    cells, and raises :class:`apc_drake.studies.runner.RunsInterrupted`.  A cell that
    fails is reported in the summary and the other cells go on.  ``field``:
    ``translational`` (the paper's sweep) or ``rotational`` (see the module docstring).
    The loop is :func:`apc_drake.studies.study.run_study`.
    """
    field = _field(field).name
    items = sweep_items(base, mass_factors, damping_ratios, field)  # all valid first
    out_dir = Path(out_dir)
    first = FIELDS[field].errors[0]
    unit = "mrad" if field == "rotational" else "mm"

    def summary(outcome):
        write_summary(outcome.results, out_dir, wall_time=outcome.wall,
                      mass_factors=mass_factors, damping_ratios=damping_ratios,
                      missing=[it.key for it in outcome.missing], failed=outcome.failed,
                      interrupted=outcome.interrupted, field=field)
        if outcome.interrupted:
            return
        if field == "rotational":
            plot_rotational_sweep_figures(out_dir, mass_factors, damping_ratios,
                                          lambda c, m, z: Cell(c, m, z, field).name)
        else:
            plot_sweep_figures(out_dir, base, mass_factors, damping_ratios,
                               lambda c, m, z: Cell(c, m, z).name)

    study = Study(kind="sweep", run=_run_cell, summary=summary, noun="cells",
                  lock_runs=True,
                  complete_info=lambda outcome: {"cells": [it.folder for it in items]},
                  describe=lambda m: f"{first}_rms {_milli(m[f'{first}_rms_window'])} {unit}")
    return run_study(study, items, out_dir, jobs=jobs, scheduler=scheduler,
                     progress=progress, recycle_after=recycle_after).results


def summary_rows(results: dict, mass_factors=MASS_FACTORS,
                 damping_ratios=DAMPING_RATIOS, field: str = "translational") -> list[dict]:
    rows = []
    f = FIELDS[field]
    a, b = f.errors
    for m in mass_factors:
        for z in damping_ratios:
            pac = results.get(Cell("pac", m, z, field))
            sota = results.get(Cell("sota", m, z, field))
            if pac is None or sota is None:
                continue
            # metrics read back from metrics.json have null for a metric with no samples
            pac = {k: (np.nan if v is None else v) for k, v in pac.items()}
            sota = {k: (np.nan if v is None else v) for k, v in sota.items()}
            row = {"mass_factor": m, "damping_ratio": z}
            for key in metric_keys(f):
                row[f"pac_{key}"] = pac[key]
                row[f"sota_{key}"] = sota[key]
            for key in (f"{a}_rms_window", f"{b}_rms_window", f"{a}_max_window",
                        f"{b}_max_window"):
                with np.errstate(all="ignore"):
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
    """A length (m), speed (m/s), angle (rad) or rate (rad/s) in thousandths, three
    significant digits."""
    if value is None or not np.isfinite(value):
        return "n/a"
    v = 1e3 * value
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def write_summary(results: dict, out_dir: Path, wall_time: float,
                  mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS,
                  missing=(), failed=None, interrupted: str | None = None,
                  field: str = "translational") -> None:
    """``summary.csv`` and ``summary.md`` of the cells in ``results``; a partial sweep
    says which cells are missing (and which failed, and why) at the top."""
    rows = summary_rows(results, mass_factors, damping_ratios, field)
    f = FIELDS[field]
    a, b = f.errors
    failed = failed or {}
    header = list(rows[0].keys()) if rows else ["mass_factor", "damping_ratio"]
    csv = [",".join(header)] + [",".join(str(r[h]) for h in header) for r in rows]
    aio.write_text(out_dir / "summary.csv", "\n".join(csv) + "\n")
    status = []
    if missing:
        why = f"interrupted ({interrupted}); " if interrupted else ""
        status = [f"**Partial sweep**: {why}{len(missing)} cell(s) missing: "
                  + ", ".join(c.name for c in missing)
                  + ". Run the same command again to resume (complete cells are kept).", ""]
        for c, reason in failed.items():
            status.append(f"- {c.name} failed: {reason}")
        if failed:
            status.append("")
    if field == "rotational":
        what = (f"Rotational impedance sweep (w_n = {NATURAL_FREQUENCY:g} rad/s, base Jbar "
                "the scenario's); errors over the torque window in mrad and mrad/s")
    else:
        what = (f"Impedance sweep (w_n = {NATURAL_FREQUENCY:g} rad/s); errors over the force "
                "window in mm and mm/s")
    md = status + [
          f"{what} (summary.csv: SI units); wall time {wall_time:.0f} s.", "",
          f"| {f.factor_label} | zeta | {a} RMS PAC | {a} RMS SoTA | red. % | {a} max PAC "
          f"| {a} max SoTA | {b} RMS PAC | {b} RMS SoTA | red. % | {b} max PAC | {b} max SoTA "
          f"| {a} own RMS PAC / SoTA | rate-sat. PAC / SoTA | failed+inaccurate QPs PAC / SoTA "
          "| crashed PAC / SoTA |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        def mm(key):
            return _milli(r[f"pac_{key}"]) + " | " + _milli(r[f"sota_{key}"])
        md.append(
            f"| {r['mass_factor']:g} | {r['damping_ratio']:g} "
            f"| {mm(f'{a}_rms_window')} | {r[f'reduction_{a}_rms_window_pct']:.0f} "
            f"| {mm(f'{a}_max_window')} "
            f"| {mm(f'{b}_rms_window')} | {r[f'reduction_{b}_rms_window_pct']:.0f} "
            f"| {mm(f'{b}_max_window')} "
            f"| {mm(f'{a}_own_rms_window').replace(' | ', ' / ')} "
            f"| {r['pac_rate_saturated_fraction']:.2f} / {r['sota_rate_saturated_fraction']:.2f} "
            f"| {100 * r['pac_qp_failed_or_inaccurate_fraction']:.2f} % / "
            f"{100 * r['sota_qp_failed_or_inaccurate_fraction']:.2f} % "
            f"| {'yes' if r['pac_crashed'] else 'no'} / {'yes' if r['sota_crashed'] else 'no'} |")
    aio.write_text(out_dir / "summary.md", "\n".join(md) + "\n")
