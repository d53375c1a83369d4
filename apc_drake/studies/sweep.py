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
import contextlib
import copy
import ctypes
import ctypes.util
import dataclasses as dc
import json
import multiprocessing
import os
import signal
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


def cells(mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS) -> list[Cell]:
    return [Cell(c, m, z) for m in mass_factors for z in damping_ratios for c in CONTROLLERS]


def cell_scenario(base: Scenario, cell: Cell) -> Scenario:
    s = copy.deepcopy(base)
    s.controller = cell.controller
    s.name = f"{base.name}_{cell.name}"
    s.impedance = ImpedanceConfig.from_design(cell.mass_factor * base.robot.mass,
                                              NATURAL_FREQUENCY, cell.damping_ratio)
    return validate(s)


def _worker_init() -> None:
    """Each worker: one thread (before NumPy), Ctrl-C left to the parent (which ends the
    workers), SIGTERM (from the parent) ends it at once, and on Linux it is killed when
    the parent dies, even by SIGKILL.  A cell cut short leaves its previous complete
    folder and a temporary sibling, which the next run into it removes."""
    threads.configure_environment()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_term)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)            # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() == 1:                        # the parent died before the prctl
            os._exit(1)


def _exit_on_term(signum, frame):
    # not SystemExit: unwinding a worker runs multiprocessing's exit handlers, which
    # wait for queue threads that can block on a parent that is gone
    os._exit(128 + signum)


def _run_cell(args):
    base_yaml, cell, out = args   # YAML text: Drake's config types do not pickle
    t0 = time.perf_counter()
    base = load_scenario(data=base_yaml)
    result = run(cell_scenario(base, cell), out_dir=out, progress=False)
    return cell, result.metrics, time.perf_counter() - t0


def _done(folder: Path, scenario: Scenario) -> dict | None:
    """The metrics of a complete cell folder whose resolved scenario is ``scenario``."""
    try:
        if aio.is_complete(folder) and \
                (folder / "scenario.yaml").read_text() == dump_scenario(scenario):
            return json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        pass
    return None


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was stopped (SIGINT or SIGTERM); the partial summary is written."""


def run_sweep(base: Scenario, out_dir, jobs: int = 2, progress: bool = True,
              mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS) -> dict:
    """Run every cell (``jobs`` processes), write the summary and figures; return
    ``{Cell: metrics}``.

    Resumable: a cell whose folder is complete and holds the same resolved scenario is
    not run again.  SIGINT or SIGTERM cancels the queued cells, ends the workers (they
    also end when this process dies, by a parent-death signal on Linux), writes a
    partial summary that lists the missing cells, and raises :class:`SweepInterrupted`.
    A cell that fails is reported in the summary and the other cells go on.
    """
    out_dir = aio.check_output_folder(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for c in cells(mass_factors, damping_ratios):
        cell_scenario(base, c)                      # every cell valid before anything runs
    base_yaml = dump_scenario(base)
    results, failed, todo = {}, {}, []
    for c in cells(mass_factors, damping_ratios):
        metrics = _done(out_dir / c.name, cell_scenario(base, c))
        if metrics is not None:
            results[c] = metrics
        else:
            todo.append((base_yaml, c, out_dir / c.name))
    if todo:                                        # no longer a complete sweep
        (out_dir / aio.COMPLETE_MARKER).unlink(missing_ok=True)
    if progress and results:
        print(f"[sweep] {len(results)} of {len(results) + len(todo)} cells already complete "
              f"in {out_dir}; running the other {len(todo)}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    interrupted = None
    previous = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise SweepInterrupted("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)
    pool = None
    try:
        if todo:
            ctx = multiprocessing.get_context("spawn")
            pool = cf.ProcessPoolExecutor(max_workers=max(1, min(jobs, len(todo))),
                                          mp_context=ctx, initializer=_worker_init)
            futures = {pool.submit(_run_cell, item): item[1] for item in todo}
            for n, future in enumerate(cf.as_completed(futures), 1):
                cell = futures[future]
                try:
                    _, metrics, wall = future.result()
                except Exception as exc:           # the cell failed; the others go on
                    failed[cell] = f"{type(exc).__name__}: {exc}"
                    if progress:
                        print(f"[sweep] {n}/{len(todo)} {cell.name}: FAILED: {failed[cell]}",
                              file=sys.stderr, flush=True)
                    continue
                results[cell] = metrics
                if progress:
                    print(f"[sweep] {n}/{len(todo)} {cell.name}: e_p_rms "
                          f"{metrics['e_p_rms_window']:.4f} m in {wall:.0f} s (elapsed "
                          f"{time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    except KeyboardInterrupt as exc:
        interrupted = "SIGTERM" if isinstance(exc, SweepInterrupted) else "SIGINT"
    finally:
        signal.signal(signal.SIGTERM, previous)
        if pool is not None:
            _stop(pool, cancel=interrupted is not None)
    all_cells = cells(mass_factors, damping_ratios)
    missing = [c for c in all_cells if c not in results]
    write_summary(results, out_dir, wall_time=time.perf_counter() - t0,
                  mass_factors=mass_factors, damping_ratios=damping_ratios,
                  missing=missing, failed=failed, interrupted=interrupted)
    if interrupted:
        raise SweepInterrupted(f"sweep interrupted ({interrupted}): {len(missing)} of "
                               f"{len(all_cells)} cells missing; run the same command again "
                               "to resume")
    plot_sweep_figures(out_dir, base, mass_factors, damping_ratios,
                       lambda c, m, z: Cell(c, m, z).name)
    if not missing:
        aio.write_json(out_dir / aio.COMPLETE_MARKER,
                       {"cells": [c.name for c in all_cells]})
    return results


def _stop(pool, cancel: bool) -> None:
    """Shut the pool down; when cancelling, drop the queued cells and end the workers
    now (a cell being written is left as its previous complete folder)."""
    if not cancel:
        pool.shutdown(wait=True)
        return
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)


def summary_rows(results: dict, mass_factors=MASS_FACTORS,
                 damping_ratios=DAMPING_RATIOS) -> list[dict]:
    rows = []
    for m in mass_factors:
        for z in damping_ratios:
            pac = results.get(Cell("pac", m, z))
            sota = results.get(Cell("sota", m, z))
            if pac is None or sota is None:
                continue
            # metrics read back from metrics.json have null for a metric with no samples
            pac = {k: (np.nan if v is None else v) for k, v in pac.items()}
            sota = {k: (np.nan if v is None else v) for k, v in sota.items()}
            row = {"mass_factor": m, "damping_ratio": z}
            for key in METRIC_KEYS:
                row[f"pac_{key}"] = pac[key]
                row[f"sota_{key}"] = sota[key]
            for key in ("e_p_rms_window", "e_v_rms_window", "e_p_max_window", "e_v_max_window"):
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
    """A length (m) or speed (m/s) in mm or mm/s, three significant digits."""
    if value is None or not np.isfinite(value):
        return "n/a"
    v = 1e3 * value
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def write_summary(results: dict, out_dir: Path, wall_time: float,
                  mass_factors=MASS_FACTORS, damping_ratios=DAMPING_RATIOS,
                  missing=(), failed=None, interrupted: str | None = None) -> None:
    """``summary.csv`` and ``summary.md`` of the cells in ``results``; a partial sweep
    says which cells are missing (and which failed, and why) at the top."""
    rows = summary_rows(results, mass_factors, damping_ratios)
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
    md = status + [
          f"Impedance sweep (w_n = {NATURAL_FREQUENCY:g} rad/s); errors over the force window "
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
