"""Monte Carlo robustness studies: both controllers on the same randomly mismatched robot.

A study draws ``N`` samples of the scenario's ``uncertainty`` section
(:class:`apc_drake.config.UncertaintyConfig`: Drake's typed distributions, written
``!Uniform {min, max}``, ``!GaussianVector {mean, stddev}``, ...): sample ``k`` uses
Drake's ``RandomGenerator`` seeded by :func:`sample_seed` (``random_seed`` and ``k``),
samples each set field's distribution from it in the schema's order
(``schema.ToDistribution(...).Sample`` or ``schema.ToDistributionVector(...).Sample``),
sets the drawn values in the plant-side fields (``mismatch``, mocap latency, wall, ...)
and uses the same seed for the sensor noise.  PAC and SoTA then run on that same drawn plant and the
same noise, each with the nominal ``robot`` model: paired samples.  Any sample can be
run again alone (``apc montecarlo ... --sample K``) and reproduces its metrics.

The runs go to Dask (:class:`apc_drake.studies.runner.DaskRunner`).  Workers return
metrics (and, with ``keep_signals``, the compressed signals); the client writes, as
each arrives, ``samples/<k>_<controller>/`` (``scenario.yaml``, ``metrics.json``,
``drawn.json``, ``signals.npz`` when kept, ``COMPLETE``) and keeps only a few numbers per run, so its
memory stays flat.  Re-running the same command skips complete samples; SIGINT or
SIGTERM stops with a partial summary.  At the end: ``summary.md``, ``summary.csv`` (one
row per run), ``montecarlo.json``, ``box_e_p.png`` and ``e_p_vs_parameters.png``.
"""

from __future__ import annotations

import copy
import csv
import json
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.common.schema import ToDistribution, ToDistributionVector

from apc_drake import io as aio
from apc_drake.analysis.plots import save_figure, subplots
from apc_drake.config import (FEEDBACK_CONTROLLERS, ConfigError, Scenario,
                              describe_distribution, dump_scenario, is_vector_field,
                              load_scenario, uncertain_fields, validate)
from apc_drake.scenarios.run import run_record, store_files
from apc_drake.studies.runner import RECYCLE_AFTER
from apc_drake.studies.study import RunItem, Study, run_study

CONTROLLERS = FEEDBACK_CONTROLLERS
SUMMARY_KEYS = ("e_p_rms_window", "e_v_rms_window", "e_p_max_window")
TIMING_KEYS = ("wall_time", "realtime_factor", "solve_ms_median", "solve_ms_p99",
               "solve_ms_max", "steps_over_period")
"""Metrics that measure the machine, not the run (left out of reproducibility checks)."""


def sample_seed(random_seed: int, k: int) -> int:
    """The seed of sample ``k`` (its parameter draws and its sensor noise)."""
    return (int(random_seed) * 1_000_003 + 7_919 * (k + 1)) % (2 ** 32)


def _set(obj, path: str, value) -> None:
    *head, last = path.split(".")
    for part in head:
        obj = getattr(obj, part)
    setattr(obj, last, value)


def draw_sample(base: Scenario, k: int) -> tuple[Scenario, dict]:
    """Sample ``k`` of ``base``: the scenario with the drawn values, and
    ``{field or field[i]: value}``.  Raises :class:`ConfigError` naming the sample and
    the field when a draw gives an invalid scenario."""
    generator = RandomGenerator(sample_seed(base.random_seed, k))
    s = copy.deepcopy(base)
    drawn = {}
    for field, dist in uncertain_fields(base.uncertainty):
        if is_vector_field(field):
            value = [float(v) for v in ToDistributionVector(dist).Sample(generator)]
            drawn.update({f"{field}[{i}]": v for i, v in enumerate(value)})
        else:
            value = float(ToDistribution(dist).Sample(generator))
            drawn[field] = value
        _set(s, field, value)
    s.random_seed = sample_seed(base.random_seed, k)
    s.name = f"{base.name}_s{k:05d}"
    try:
        validate(s)
    except ConfigError as exc:
        raise ConfigError(f"uncertainty: sample {k} draws an invalid scenario: {exc}",
                          "uncertainty") from None
    return s, drawn


def run_name(k: int, controller: str) -> str:
    return f"{k:05d}_{controller}"


def _run_one(args):
    """On a Dask worker: sample k with one controller; returns (metrics, files)."""
    base_yaml, k, controller, keep_signals = args
    base = load_scenario(data=base_yaml)
    s, drawn = draw_sample(base, k)
    s.controller = controller
    metrics, files = run_record(s, keep_signals)
    files["drawn.json"] = aio.json_text(drawn).encode()
    return metrics, files


LOST_DISTANCE = 1.0
"""A run whose tool strays more than this (m) from its reference counts as lost (the
force pulse itself displaces it by 0.36 m at the base impedance)."""


def succeeded(metrics: dict) -> bool:
    """A run counts as a success when the robot did not crash, did not stray beyond
    :data:`LOST_DISTANCE` from its reference, its estimate was never degraded (or no
    estimator was used) and at most half the QPs failed."""
    return (not metrics.get("crashed") and not metrics.get("estimate_degraded", False)
            and (metrics.get("tracking_error_max") or 0.0) <= LOST_DISTANCE
            and (metrics.get("qp_failed_or_inaccurate_fraction") or 0.0) <= 0.5)


def _record_row(record: dict) -> dict:
    m = record["metrics"]
    row = {"sample": record["sample"], "controller": record["controller"],
           "success": succeeded(m)}
    for key in SUMMARY_KEYS + ("contact_losses", "crashed"):
        row[key] = m.get(key)
    windows = m.get("steady_windows") or []
    row["force_std"] = (float(np.mean([w["normal_force_std"] for w in windows]))
                        if windows else None)
    row.update(record["drawn"])
    return row


def montecarlo_items(base: Scenario, samples: int,
                     keep_signals: bool = False) -> tuple[list[RunItem], dict]:
    """Both controllers on each of ``samples`` draws, every draw validated: the run
    items and ``{run name: drawn values}``."""
    if samples < 1:
        raise ConfigError(f"--samples: must be >= 1, got {samples}", "samples")
    base_yaml = dump_scenario(base)
    items, drawn_of = [], {}
    for k in range(samples):
        s, drawn = draw_sample(base, k)
        for c in CONTROLLERS:
            s.controller = c
            items.append(RunItem(
                key=run_name(k, c), folder=run_name(k, c), scenario_yaml=dump_scenario(s),
                task=(base_yaml, k, c, keep_signals),
                manifest={"sample": k, "controller": c}, title=f"sample {k} {c}"))
            drawn_of[run_name(k, c)] = drawn
    return items, drawn_of


def run_montecarlo(base: Scenario, samples: int, out_dir, jobs: int = 2,
                   scheduler: str | None = None, keep_signals: bool = False,
                   progress: bool = True, recycle_after: int = RECYCLE_AFTER) -> list[dict]:
    """Run ``samples`` paired samples of ``base`` (see the module docstring); returns the
    summary rows (one per run).  ``recycle_after``: see
    :class:`apc_drake.studies.runner.DaskRunner`."""
    items, drawn = montecarlo_items(base, samples, keep_signals)  # all valid before writing
    rows: list[dict] = []

    def summary(outcome):
        for it in items:
            if it.key in outcome.results:
                rows.append(_record_row({**it.manifest, "drawn": drawn[it.key],
                                         "metrics": outcome.results[it.key]}))
        rows.sort(key=lambda r: (r["sample"], r["controller"]))
        write_summary(rows, Path(out_dir), base, samples, outcome.wall, outcome.workers,
                      outcome.failed, outcome.interrupted)

    study = Study(kind="montecarlo", run=_run_one, summary=summary, container="samples",
                  base_yaml=dump_scenario(base),
                  complete_info=lambda outcome: {"samples": samples, "runs": len(rows)})
    run_study(study, items, out_dir, jobs=jobs, scheduler=scheduler, progress=progress,
              recycle_after=recycle_after)
    return rows


def rewrite_summary(out_dir) -> dict:
    """Rebuild the summary of a finished (or partial) study from what it stored: the
    rows of ``summary.csv`` (for the drawn values) and each run's ``metrics.json`` (so a
    changed success rule or summary applies without running anything again)."""
    out_dir = Path(out_dir)
    info = json.loads((out_dir / "montecarlo.json").read_text())
    base = load_scenario(out_dir / "scenario.yaml")
    rows = []
    with open(out_dir / "summary.csv") as f:
        for row in csv.DictReader(f):
            k, c = int(row["sample"]), row["controller"]
            folder = out_dir / "samples" / run_name(k, c)
            if not aio.is_complete(folder):
                continue
            drawn = {key: float(v) for key, v in row.items() if "." in key and v != ""}
            metrics = json.loads((folder / "metrics.json").read_text())
            rows.append(_record_row({"sample": k, "controller": c, "drawn": drawn,
                                     "metrics": metrics}))
    rows.sort(key=lambda r: (r["sample"], r["controller"]))
    return write_summary(rows, out_dir, base, info["samples"], info["wall_time"],
                         info.get("workers"), info.get("failed") or {},
                         info.get("interrupted"))


def rerun_sample(base: Scenario, k: int, out_dir, keep_signals: bool = True) -> dict:
    """Run sample ``k`` alone (both controllers, in this process) into
    ``out_dir/<k>_<controller>``; returns ``{controller: metrics}``."""
    draw_sample(base, k)                                 # valid before anything is written
    for c in CONTROLLERS:
        aio.check_folder_target(Path(out_dir) / run_name(k, c), "run")
    out = {}
    for c in CONTROLLERS:
        metrics, files = _run_one((dump_scenario(base), k, c, keep_signals))
        store_files(Path(out_dir) / run_name(k, c), files, {"sample": k, "controller": c})
        out[c] = metrics
    return out


def bootstrap_interval(values: np.ndarray, statistic=np.median, resamples: int = 2000,
                       seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic(values)`` (``scipy.stats.bootstrap``,
    seeded: the same values give the same interval)."""
    from scipy.stats import bootstrap

    values = np.asarray(values, float)
    if values.size < 2:
        return float("nan"), float("nan")
    import inspect

    generator = np.random.default_rng(seed)
    # SciPy 1.15 renamed random_state to rng (SPEC 7); take whichever this SciPy has
    seeding = ({"rng": generator} if "rng" in inspect.signature(bootstrap).parameters
               else {"random_state": generator})
    res = bootstrap((values,), statistic, n_resamples=resamples, confidence_level=level,
                    method="percentile", vectorized=True, **seeding)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def summarize(rows: list[dict]) -> dict:
    """Per controller: runs, success rate, median and 5-95 % range of each summary key
    (successful runs); paired PAC - SoTA differences of e_p and e_v (and on the wall of
    the steady normal-force std and the contact losses) over the samples where both
    succeeded, with bootstrap 95 % intervals of the median."""
    out = {"controllers": {}, "paired": {}}
    by = {c: [r for r in rows if r["controller"] == c] for c in CONTROLLERS}
    for c, rs in by.items():
        ok = [r for r in rs if r["success"]]
        entry = {"runs": len(rs), "success_rate": len(ok) / len(rs) if rs else float("nan")}
        for key in SUMMARY_KEYS + ("force_std", "contact_losses"):
            v = np.array([r[key] for r in ok if r.get(key) is not None], float)
            entry[key] = ({"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
                           "p95": float(np.percentile(v, 95))} if v.size else None)
        out["controllers"][c] = entry
    pac = {r["sample"]: r for r in by["pac"] if r["success"]}
    sota = {r["sample"]: r for r in by["sota"] if r["success"]}
    both = sorted(set(pac) & set(sota))
    for key in ("e_p_rms_window", "e_v_rms_window", "force_std", "contact_losses"):
        d = np.array([pac[k][key] - sota[k][key] for k in both
                      if pac[k].get(key) is not None and sota[k].get(key) is not None], float)
        if d.size:
            lo, hi = bootstrap_interval(d)
            out["paired"][key] = {"samples": int(d.size), "median": float(np.median(d)),
                                  "ci95": [lo, hi],
                                  "pac_better_fraction": float(np.mean(d < 0))}
    return out


def write_summary(rows, out_dir: Path, base: Scenario, samples: int, wall: float, workers,
                  failed: dict, interrupted) -> dict:
    """``summary.csv``, ``summary.md``, ``montecarlo.json`` and the plots."""
    info = summarize(rows)
    params = uncertain_fields(base.uncertainty)
    drawn_keys = sorted({k for r in rows for k in r if "." in k})
    with aio.atomic_open(out_dir / "summary.csv", "w") as f:
        cols = ["sample", "controller", "success", *SUMMARY_KEYS, "force_std",
                "contact_losses", "crashed", *drawn_keys]
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    aio.write_json(out_dir / "montecarlo.json",
                   {"scenario": base.name, "samples": samples, "runs": len(rows),
                    "wall_time": wall, "workers": workers, "failed": failed,
                    "interrupted": interrupted, **info})
    mm = lambda v: "-" if v is None else f"{1e3 * v:.2f}"        # noqa: E731
    lines = [f"# Monte Carlo: {base.name}, {samples} paired samples", ""]
    if interrupted:
        lines += [f"**Interrupted ({interrupted})**: {2 * samples - len(rows)} of "
                  f"{2 * samples} runs missing; run the same command again to resume.", ""]
    if failed:
        lines += [f"**{len(failed)} runs failed**: " + ", ".join(sorted(failed)), ""]
    lines += [f"{len(rows)} runs in {wall:.0f} s on {workers or '?'} workers.", "",
              "Randomized (plant side; the controllers keep the nominal model):", ""]
    for field, dist in params:
        lines.append(f"- `{field}`: `{describe_distribution(dist)}`")
    lines += ["", f"Success: not crashed, within {LOST_DISTANCE:g} m of the reference, the "
              "estimate never degraded, at most half the QPs failed.", "",
              "| controller | runs | success | e_p RMS median (mm) | e_p 5-95 % (mm) | "
              "e_v RMS median (mm/s) | e_v 5-95 % (mm/s) | force std median (5-95 %) (N) | "
              "contact losses median |", "|---|---|---|---|---|---|---|---|---|"]
    for c, e in info["controllers"].items():
        ep, ev, fs, cl = (e.get(k) for k in ("e_p_rms_window", "e_v_rms_window", "force_std",
                                              "contact_losses"))
        lines.append(
            f"| {c} | {e['runs']} | {100 * e['success_rate']:.0f} % | "
            f"{mm(ep and ep['median'])} | {mm(ep and ep['p5'])} - {mm(ep and ep['p95'])} | "
            f"{mm(ev and ev['median'])} | {mm(ev and ev['p5'])} - {mm(ev and ev['p95'])} | "
            f"{_range3(fs)} | "
            f"{'-' if not cl else format(cl['median'], 'g')} |")
    lines += ["", "Paired differences PAC - SoTA (samples where both succeeded; negative: PAC "
              "better), median with a bootstrap 95 % interval:", ""]
    units = {"e_p_rms_window": (mm, "mm"), "e_v_rms_window": (mm, "mm/s"),
             "force_std": (lambda v: f"{v:.3f}", "N"),
             "contact_losses": (lambda v: f"{v:g}", "losses")}
    for key, d in info["paired"].items():
        fmt, unit = units[key]
        lines.append(f"- {key}: {fmt(d['median'])} {unit} [{fmt(d['ci95'][0])}, "
                     f"{fmt(d['ci95'][1])}] over {d['samples']} samples; PAC lower in "
                     f"{100 * d['pac_better_fraction']:.0f} %")
    key, label, stem = _plotted(rows)
    lines += ["", f"![{label} per controller](box_{stem}.png)", "",
              f"![{label} against each parameter]({stem}_vs_parameters.png)", ""]
    aio.write_text(out_dir / "summary.md", "\n".join(lines))
    _plots(rows, drawn_keys, out_dir)
    return info


def _range3(entry) -> str:
    if not entry:
        return "-"
    return f"{entry['median']:.3f} ({entry['p5']:.3f} - {entry['p95']:.3f})"


def _plotted(rows) -> tuple[str, str, str]:
    """What the plots show: e_p (mm) when the runs have a force window, else (a wall
    study) the steady normal-force std (N).  (key, label, file stem)."""
    if any(r.get("e_p_rms_window") is not None for r in rows):
        return "e_p_rms_window", "e_p", "e_p"
    return "force_std", "steady normal-force std", "force_std"


def _plots(rows, drawn_keys, out_dir: Path) -> None:
    colors = {"pac": "tab:blue", "sota": "tab:red"}
    key, _, stem = _plotted(rows)
    scale, ylabel = ((1e3, "$e_p$ RMS over the force window (mm)") if key == "e_p_rms_window"
                     else (1.0, "steady normal-force std (N)"))
    fig, ax = subplots(1, 1, figsize=(5, 4))
    data = [[scale * r[key] for r in rows if r["controller"] == c and r["success"]
             and r.get(key) is not None] for c in CONTROLLERS]
    if all(data):
        ax.boxplot(data)
        ax.set_xticks([1, 2], ["PAC", "SoTA"])
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    save_figure(fig, out_dir / f"box_{stem}.png")
    n = max(1, len(drawn_keys))
    cols = min(3, n)
    nrows = (n + cols - 1) // cols
    fig, axes = subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), squeeze=False)
    for i, param in enumerate(drawn_keys):
        a = axes[i // cols, i % cols]
        for c in CONTROLLERS:
            pts = [(r[param], scale * r[key]) for r in rows
                   if r["controller"] == c and r["success"] and r.get(key) is not None]
            if pts:
                x, y = zip(*pts)
                a.scatter(x, y, s=8, color=colors[c], label=c)
        a.set_xlabel(param, fontsize=8)
        a.set_yscale("log")
        if i % cols == 0:
            a.set_ylabel("$e_p$ (mm)" if key == "e_p_rms_window" else "force std (N)")
    if drawn_keys and axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=8)
    save_figure(fig, out_dir / f"{stem}_vs_parameters.png")


def deterministic(metrics: dict) -> dict:
    """The metrics without the machine-dependent timings (:data:`TIMING_KEYS`)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


__all__ = ["draw_sample", "run_montecarlo", "rerun_sample", "sample_seed", "summarize",
           "bootstrap_interval", "succeeded", "deterministic"]
