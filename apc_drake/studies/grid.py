"""A full-factorial grid over any scenario fields, for both controllers, on Dask.

``apc grid SCENARIO --axis 'FIELD: [V1, V2, ...]' [--axis ...]`` runs every combination of
the axis values (each a YAML value for the dotted scenario field, validated like a
``--set``) with PAC and with SoTA, on :class:`apc_drake.studies.runner.DaskRunner`, and
writes

* ``runs/<cell>_<controller>/`` per run: the resolved ``scenario.yaml`` and
  ``metrics.json`` (``signals.npz`` too with ``keep_signals``);
* ``grid.csv`` and ``grid.md``: one row per run with the axis values and, on the wall,
  first contact, contact losses after it, normal-force mean / std / peak-to-peak per
  steady window, peak force, max pitch, time at a thrust or thrust-rate limit, failed and
  inaccurate QPs, crash and its reason; and per cell the SoTA / PAC ratio of the steady
  force standard deviation;
* ``grid.json``: the axes, the rows and the study's wall time.

Every cell is validated before anything runs; the same command again resumes (runs whose
folder is complete with the same resolved scenario are not run again); SIGINT / SIGTERM
stop it with the rows so far written.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
from pathlib import Path

import numpy as np
import yaml

from apc_drake import io as aio
from apc_drake.config import (FEEDBACK_CONTROLLERS, ConfigError, Scenario, dump_scenario,
                              load_scenario)
from apc_drake.scenarios.run import run_record
from apc_drake.studies.runner import RECYCLE_AFTER
from apc_drake.studies.study import RunItem, Study, run_study

__all__ = ["parse_axis", "cell_overrides", "grid_items", "run_grid", "CONTROLLERS"]

CONTROLLERS = FEEDBACK_CONTROLLERS


def parse_axis(text: str) -> tuple[str, list]:
    """``'FIELD: [V1, V2]'`` -> (FIELD, [V1, V2]); a clear error for anything else."""
    try:
        node = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--axis {text!r}: not YAML ({exc})", "--axis") from None
    if not (isinstance(node, dict) and len(node) == 1):
        raise ConfigError(f"--axis {text!r}: give one 'FIELD: [VALUE, ...]' per --axis",
                          "--axis")
    (field, values), = node.items()
    if not (isinstance(field, str) and field):
        raise ConfigError(f"--axis {text!r}: the field must be a dotted scenario path",
                          "--axis")
    if not (isinstance(values, list) and values):
        raise ConfigError(f"--axis {text!r}: {field} needs a non-empty list of values",
                          field)
    if len(values) != len({json.dumps(v, sort_keys=True) for v in values}):
        raise ConfigError(f"--axis {text!r}: {field} repeats a value", field)
    return field, values


def _nested(field: str, value) -> dict:
    out = value
    for part in reversed(field.split(".")):
        out = {part: out}
    return out


def cell_overrides(axes: list[tuple[str, list]]) -> list[dict]:
    """Every combination of the axis values: ``[{field: value, ...}, ...]``."""
    fields = [f for f, _ in axes]
    if len(set(fields)) != len(fields):
        raise ConfigError(f"--axis: a field is given twice ({fields})", "--axis")
    return [dict(zip(fields, combo)) for combo in itertools.product(*(v for _, v in axes))]


def _shown_as_is(value) -> bool:
    """A number, a word, or a list of them: short enough for a folder name."""
    scalar = (int, float, str, bool)
    return isinstance(value, scalar) or (isinstance(value, list)
                                         and all(isinstance(v, scalar) for v in value))


def _short(value) -> str:
    if isinstance(value, list):     # [25, 25, 25] -> 25; [1, 2] -> 1-2
        value = value[0] if len(set(map(str, value))) == 1 else "-".join(map(str, value))
    return str(value).replace("/", "_").replace(" ", "")


def value_label(axes, field: str, value) -> str:
    """How a value shows in folder names and tables: itself (:func:`_short`) when it is
    a number, a word or a list of them, else ``v<i>`` (its place on the axis)."""
    if _shown_as_is(value):
        return _short(value)
    return f"v{dict(axes)[field].index(value) + 1}"


def cell_name(cell: dict, axes) -> str:
    """A folder name for a cell: ``field=value`` joined by ``__``."""
    return "__".join(f"{k.split('.')[-1]}={value_label(axes, k, v)}" for k, v in cell.items())


def cell_scenario(base_yaml: str, cell: dict, controller: str) -> Scenario:
    """The scenario of one run: the base, the cell's values, the controller."""
    snippets = [json.dumps(_nested(f, v)) for f, v in cell.items()]
    snippets.append(json.dumps({"controller": controller}))
    return load_scenario(data=base_yaml, overrides=snippets)


def _run_one(args):
    """On a Dask worker: one run; returns (metrics, files)."""
    base_yaml, cell, controller, keep_signals = args
    return run_record(cell_scenario(base_yaml, cell, controller), keep_signals)


def _row(cell: dict, controller: str, m: dict) -> dict:
    row = {k: v for k, v in cell.items()}
    row["controller"] = controller
    for key in ("first_contact_time", "contact_losses", "contact_loss_duration",
                "peak_force", "max_pitch_deg", "thrust_saturated_fraction",
                "any_limit_fraction", "qp_failures", "qp_inaccurate", "crashed",
                "crash_time", "crash_reason", "tracking_error_max"):
        row[key] = m.get(key)
    for i, w in enumerate(m.get("steady_windows") or []):
        row[f"w{i + 1}_force_mean"] = w["normal_force_mean"]
        row[f"w{i + 1}_force_std"] = w["normal_force_std"]
        row[f"w{i + 1}_force_p2p"] = w["normal_force_peak_to_peak"]
    return row


def grid_items(base: Scenario, axes: list[tuple[str, list]], keep_signals: bool = False,
               controllers=CONTROLLERS) -> list[RunItem]:
    """Every run of the grid (each cell with each controller), each validated."""
    if not axes:
        raise ConfigError("--axis: give at least one axis", "--axis")
    base_yaml = dump_scenario(base)
    items = []
    for cell in cell_overrides(axes):
        for c in controllers:
            name = f"{cell_name(cell, axes)}_{c}"
            items.append(RunItem(
                key=name, folder=name,
                scenario_yaml=dump_scenario(cell_scenario(base_yaml, cell, c)),
                task=(base_yaml, cell, c, keep_signals),
                manifest={"cell": cell, "controller": c},
                title=f"{cell_name(cell, axes)} {c}"))
    return items


def run_grid(base: Scenario, axes: list[tuple[str, list]], out_dir, jobs: int = 2,
             scheduler: str | None = None, keep_signals: bool = False,
             progress: bool = True, recycle_after: int = RECYCLE_AFTER,
             controllers=CONTROLLERS) -> list[dict]:
    """Run the grid (see the module docstring); returns the rows, one per run."""
    items = grid_items(base, axes, keep_signals, controllers)   # all valid before running
    rows: list[dict] = []

    def summary(outcome):
        rows.extend(_row(it.manifest["cell"], it.manifest["controller"],
                         outcome.results[it.key])
                    for it in items if it.key in outcome.results)
        write_grid(rows, axes, out_dir, outcome.wall, outcome.failed, outcome.interrupted,
                   len(items))

    out_dir = Path(out_dir)
    study = Study(kind="grid", run=_run_one, summary=summary, container="runs",
                  base_yaml=dump_scenario(base))
    run_study(study, items, out_dir, jobs=jobs, scheduler=scheduler, progress=progress,
              recycle_after=recycle_after)
    return rows


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, list):
        return _short(v)
    return str(v)


def write_grid(rows, axes, out_dir: Path, wall: float, failed: dict, interrupted,
               total: int) -> None:
    """grid.csv, grid.md and grid.json (see the module docstring)."""
    fields = [f for f, _ in axes]
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (value_label(axes, k, v) if k in fields else
                             _short(v) if isinstance(v, list) else v) for k, v in r.items()})
    aio.write_text(out_dir / "grid.csv", buf.getvalue())

    windows = sorted({int(k[1:].split("_")[0]) for r in rows for k in r
                      if k.startswith("w") and k.endswith("_force_std")})
    head = [f.split(".")[-1] for f in fields] + ["ctrl", "losses", "peak N"]
    head += [f"w{i} mean / std / p2p N" for i in windows]
    head += ["max pitch deg", "at a limit", "QP failed / inacc.", "crashed"]
    lines = [f"# Grid over {', '.join(fields)}", "",
             f"{len(rows)} of {total} runs in {wall:.0f} s"
             + (f"; interrupted by {interrupted}" if interrupted else "")
             + (f"; {len(failed)} failed: {', '.join(sorted(failed))}" if failed else ""), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [value_label(axes, f, r[f]) for f in fields] + [
            r["controller"], _fmt(r["contact_losses"]),
                                                _fmt(r["peak_force"])]
        for i in windows:
            cells.append(" / ".join(_fmt(r.get(f"w{i}_force_{q}")) for q in ("mean", "std", "p2p")))
        crash = "no" if not r["crashed"] else f"{r['crash_reason']} at {r['crash_time']:.2f} s"
        cells += [_fmt(r["max_pitch_deg"]),
                  f"{100 * (r['any_limit_fraction'] or 0):.1f} %",
                  f"{r['qp_failures']} / {r['qp_inaccurate']}", crash]
        lines.append("| " + " | ".join(cells) + " |")
    ratios = _std_ratios(rows, fields, windows)
    if ratios:
        lines += ["", "Per cell, SoTA / PAC steady normal-force std "
                      "(> 1: the baseline rings more):", "",
                  "| " + " | ".join([f.split(".")[-1] for f in fields]
                                    + [f"w{i}" for i in windows]) + " |",
                  "|" + "---|" * (len(fields) + len(windows))]
        for cell, values in ratios:
            lines.append("| " + " | ".join([value_label(axes, f, cell[f]) for f in fields]
                                           + [_fmt(v) for v in values]) + " |")
    legend = [f"- {f} {value_label(axes, f, v)}: `{json.dumps(v)}`" for f, vs in axes
              for v in vs if not _shown_as_is(v)]
    if legend:
        lines += ["", "Values shown by their place on the axis:", ""] + legend
    aio.write_text(out_dir / "grid.md", "\n".join(lines) + "\n")
    aio.write_json(out_dir / "grid.json", {"axes": [[f, v] for f, v in axes], "rows": rows,
                                           "wall_time": wall, "failed": failed,
                                           "interrupted": interrupted})


def _std_ratios(rows, fields, windows):
    by = {}
    for r in rows:
        by.setdefault(json.dumps({f: r[f] for f in fields}, sort_keys=True), {})[
            r["controller"]] = r
    out = []
    for key, pair in by.items():
        if "pac" in pair and "sota" in pair:
            values = []
            for i in windows:
                a, b = pair["pac"].get(f"w{i}_force_std"), pair["sota"].get(f"w{i}_force_std")
                values.append(b / a if a and b is not None and np.isfinite(a) and a > 0
                              else None)
            out.append((json.loads(key), values))
    return out
