"""The ``apc`` command line: run scenarios, sweep the impedance, render diagrams, reports.

``main()`` only parses arguments; the work is done by :func:`apc_drake.scenarios.run.run`
and the other library functions.
"""

from __future__ import annotations

import argparse
import math
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from apc_drake import threads

try:
    threads.configure_environment()   # one thread per process, before NumPy starts
except ValueError:
    pass                              # reported by main()

import numpy as np  # noqa: E402

from apc_drake.config import FEEDBACK_CONTROLLERS, ConfigError, load_scenario  # noqa: E402


def _load(args):
    from apc_drake.scenarios.run import check_scenario

    return load_scenario(args.scenario, overrides=args.set, checks=check_scenario)


def _add_scenario_args(p):
    p.add_argument("scenario", type=Path, help="scenario YAML file (see diagrams/)")
    p.add_argument("--set", action="append", default=[], metavar="YAML",
                   help="override as a YAML snippet, e.g. --set 'controller: sota' or "
                        "--set '{impedance: {damping_ratio: 0.5}}' (repeatable)")


def cmd_run(args) -> int:
    threads.start_warm_ups()    # a first run: the QP solver compiles while Drake loads
    from apc_drake.scenarios.run import run

    scenario = _load(args)
    out = args.out or Path("results") / f"{scenario.name}_{scenario.controller}"
    meshcat = None
    if args.meshcat:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
        print(f"Meshcat: open {meshcat.web_url()} in a browser", flush=True)
    result = run(scenario, out_dir=out, progress=not args.quiet, meshcat=meshcat,
                 record=args.record)
    if args.record:
        print(f"Meshcat recording in {args.record}")
    m = result.metrics
    print(f"results in {out}")
    keys = ("e_p_rms_window", "e_p_own_rms_window", "e_v_rms_window", "e_p_rms", "e_v_rms",
            "solve_ms_median", "solve_ms_p99", "solve_ms_max", "steps_over_period",
            "deadline_fallbacks", "qp_cond_max", "qp_failures", "qp_inaccurate",
            "thrust_saturated_fraction", "first_contact_time", "contact_losses", "peak_force",
            "max_penetration", "max_pitch_deg", "surface_offset_error",
            "surface_normal_error_deg", "realtime_factor", "crashed")
    for k in keys:
        v = m.get(k)
        if k not in m or (isinstance(v, float) and math.isnan(v)):
            continue        # not measured in this scenario (no pulse window, no wall)
        print(f"  {k:28s} {v:.6g}" if isinstance(v, float) else f"  {k:28s} {v}")
    for w in m.get("steady_windows") or []:
        print(f"  steady force {w['start']:g}-{w['end']:g} s   mean {w['normal_force_mean']:.4g} N,"
              f" std {w['normal_force_std']:.4g} N (steady_windows in metrics.json)")
    for line in m.get("warnings", []):
        print(f"apc: warning: {line}", file=sys.stderr)
    return 0


def cmd_compile(args) -> int:
    from apc_drake.scenarios.run import check_scenario, compile_kernels

    if args.set and not args.scenarios:
        print("apc compile: --set needs a SCENARIO to apply to (without one the package's "
              "defaults are compiled)", file=sys.stderr)
        return 2
    scenarios = [load_scenario(path, overrides=args.set, checks=check_scenario)
                 for path in args.scenarios]
    seconds = compile_kernels(scenarios, progress=not args.quiet)
    print(f"compiled in {seconds:.0f} s (cached: later runs of these scenarios start "
          f"simulating within seconds)")
    return 0


def _add_dask_args(p, keep_signals: bool = True) -> None:
    """The options of the commands that run on Dask (sweep, montecarlo, grid)."""
    from apc_drake.studies.runner import RECYCLE_AFTER

    p.add_argument("--jobs", type=_positive_int, default=2,
                   help="local Dask worker processes (default 2)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster (tcp://HOST:PORT) instead of local "
                        "worker processes")
    if keep_signals:
        p.add_argument("--keep-signals", action="store_true",
                       help="keep every run's signals (compressed signals.npz per run)")
    p.add_argument("--recycle-after", type=_int_at_least(0), default=RECYCLE_AFTER,
                   metavar="RUNS",
                   help="each worker runs its runs in a child process replaced after this "
                        f"many runs, which bounds the memory Drake 1.51 leaks per run "
                        f"(default {RECYCLE_AFTER}; 0: run in the worker itself)")
    p.add_argument("--quiet", action="store_true")


def cmd_sweep(args) -> int:
    from apc_drake.studies.runner import RunsInterrupted
    from apc_drake.studies.sweep import run_sweep

    scenario = _load(args)
    out = args.out or Path("results") / f"sweep_{scenario.name}"
    try:
        run_sweep(scenario, out, jobs=args.jobs, progress=not args.quiet,
                  mass_factors=args.mass_factors, damping_ratios=args.damping_ratios,
                  scheduler=args.scheduler, recycle_after=args.recycle_after,
                  field=args.field)
    except RunsInterrupted as exc:
        print(f"apc: sweep interrupted ({exc.signal_name}); the cells missing are listed in "
              f"{out / 'summary.md'}; run the same command again to resume", file=sys.stderr)
        return 143 if exc.signal_name == "SIGTERM" else 130
    print(f"sweep results in {out}")
    return 0


def cmd_grid(args) -> int:
    from apc_drake.studies.grid import parse_axis, run_grid
    from apc_drake.studies.runner import RunsInterrupted

    scenario = _load(args)
    axes = [parse_axis(text) for text in args.axis]
    out = args.out or Path("results") / f"grid_{scenario.name}"
    try:
        rows = run_grid(scenario, axes, out, jobs=args.jobs, scheduler=args.scheduler,
                 keep_signals=args.keep_signals, progress=not args.quiet,
                 recycle_after=args.recycle_after, controllers=args.controllers)
    except RunsInterrupted as exc:
        print(f"apc: grid interrupted ({exc.signal_name}); rows so far in {out}/grid.md; "
              "run the same command again to resume", file=sys.stderr)
        return 143 if exc.signal_name == "SIGTERM" else 130
    print(f"grid results in {out} ({out / 'grid.md'})")
    expected = len(args.controllers) * int(np.prod([len(v) for _, v in axes]))
    if len(rows) < expected:
        print(f"apc: {expected - len(rows)} of {expected} runs failed (see {out / 'grid.md'})",
              file=sys.stderr)
        return 1
    return 0


def _controllers(text: str) -> tuple:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in FEEDBACK_CONTROLLERS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"controllers are pac and/or sota, got {text!r}")
    return names


def cmd_montecarlo(args) -> int:
    from apc_drake.studies.montecarlo import (deterministic, rerun_sample, run_montecarlo,
                                              summarize)
    from apc_drake.studies.runner import RunsInterrupted

    scenario = _load(args)
    out = args.out or Path("results") / f"montecarlo_{scenario.name}"
    if args.sample is not None:
        if not 0 <= args.sample < args.samples:
            print(f"apc: --sample {args.sample}: must be in [0, --samples {args.samples})",
                  file=sys.stderr)
            return 2
        from apc_drake import io as aio

        aio.claim_folder(out, "montecarlo")
        target = aio.subfolder(out, "rerun")
        metrics = rerun_sample(scenario, args.sample, target, keep_signals=True)
        print(f"sample {args.sample} in {target}")
        for c, m in metrics.items():
            m = deterministic(m)
            print(f"  {c}: e_p_rms_window {m['e_p_rms_window']}, crashed {m['crashed']}")
        return 0
    try:
        rows = run_montecarlo(scenario, args.samples, out, jobs=args.jobs,
                              scheduler=args.scheduler, keep_signals=args.keep_signals,
                              progress=not args.quiet, recycle_after=args.recycle_after)
    except RunsInterrupted as exc:
        print(f"apc: Monte Carlo interrupted ({exc.signal_name}); partial summary in {out}; "
              "run the same command again to resume", file=sys.stderr)
        return 143 if exc.signal_name == "SIGTERM" else 130
    info = summarize(rows)
    print(f"Monte Carlo results in {out}")
    for c, e in info["controllers"].items():
        ep, fs = e["e_p_rms_window"], e["force_std"]
        shown = (f"e_p RMS median {1e3 * ep['median']:.2f} mm" if ep is not None else
                 f"steady force std median {fs['median']:.3f} N" if fs is not None else
                 "no metric to show")
        print(f"  {c}: success {100 * e['success_rate']:.0f} %, {shown}")
    return 0


def _int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


_positive_int = _int_at_least(1)


def _factors(text: str) -> tuple:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated positive numbers, got {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0 for v in values) or \
            len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f"must be distinct comma-separated positive numbers, got {text!r}")
    return values


def cmd_diagram(args) -> int:
    from apc_drake import io as aio
    from apc_drake.scenarios.build import build_closed_loop
    from apc_drake.scenarios.station import make_hexarotor_station

    scenario = _load(args)
    out = Path(args.output)
    if out.suffix.lower() not in (".dot", ".svg", ".png"):
        raise aio.OutputError(f"{out}: the diagram is written as .svg, .png or .dot")
    dot_path = out.with_suffix(".dot")
    aio.check_output_file(out)
    aio.check_output_file(dot_path)
    system = (make_hexarotor_station(scenario) if args.station
              else build_closed_loop(scenario).diagram)
    dot = system.GetGraphvizString(max_depth=args.depth)
    if out.suffix == ".dot":
        aio.write_owned_file(out, dot)
        print(f"wrote {out}")
        return 0
    aio.write_owned_file(dot_path, dot)
    exe = shutil.which("dot")
    if exe is None:
        print(f"wrote {dot_path}; the Graphviz 'dot' program is missing, so no {out.suffix} "
              "was rendered. Install it (Debian/Ubuntu: 'sudo apt-get install graphviz', "
              f"macOS: 'brew install graphviz') and run: dot -T{out.suffix[1:]} {dot_path} "
              f"-o {out}", file=sys.stderr)
        return 1
    fmt = out.suffix[1:] or "svg"
    rendered = subprocess.run([exe, f"-T{fmt}", str(dot_path)], check=True,
                              capture_output=True).stdout
    aio.write_owned_file(out, rendered)
    print(f"wrote {out} (and {dot_path})")
    return 0


def cmd_report(args) -> int:
    from apc_drake.analysis.report import write_report

    from apc_drake import io as aio
    from apc_drake.studies.montecarlo import rewrite_summary

    for folder in args.folders:                 # all checked before any is written
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"{folder}: no such results folder")
        problem = aio.foreign_content(folder)
        if problem is not None:
            raise aio.OutputError(f"{folder}: {problem}; apc report writes only into "
                                  "results folders apc wrote")
    if args.page is not None:
        if len(args.folders) != 1:
            raise aio.OutputError("--page publishes one folder's report; give one folder")
        from apc_drake.analysis.report import write_page

        print(f"wrote {write_page(args.folders[0], args.page)}")
        return 0
    for folder in args.folders:
        if (Path(folder) / "montecarlo.json").is_file():
            rewrite_summary(folder)     # rebuilt from the stored runs
        if ((Path(folder) / "grid.json").is_file() and (Path(folder) / "grid.md").is_file()
                or (Path(folder) / "montecarlo.json").is_file()):
            from apc_drake.analysis.report import report_text

            page = Path(folder) / "report.md"
            aio.write_text(page, report_text(folder))
            print(f"wrote {page}")
            continue
        print(f"wrote {write_report(folder)}")
    return 0


def cmd_compare(args) -> int:
    from apc_drake.analysis.report import compare_report

    print(f"wrote {compare_report(args.runs, args.out)}")
    return 0


def cmd_capacity(args) -> int:
    from apc_drake.hexarotor.allocation import (RobotModel, allocation_condition_number,
                                                push_capacity)

    scenario = _load(args)
    r = scenario.robot
    model = RobotModel.from_config(r)
    print(f"allocation condition number: {allocation_condition_number(r):.4f}")
    print(f"thrust range per rotor: [{model.thrust_min:.4f}, {model.thrust_max:.4f}] N")
    print(f"hover thrust per rotor: {np.round(model.hover_thrust, 4).tolist()} N")
    for pitch in (-2.0, -1.0, 0.0, 1.0, 2.0, 5.0):
        print(f"push capacity along +x_W at pitch {pitch:+.0f} deg: "
              f"{push_capacity(r, pitch_deg=pitch):.3f} N")
    return 0


def cmd_fields(args) -> int:
    """Print (or write with ``-o``) the scenario field reference generated from the
    configuration schema (:func:`apc_drake.fields.field_reference`)."""
    from apc_drake import io as aio
    from apc_drake.fields import field_reference

    text = field_reference()
    if args.output is None:
        sys.stdout.write(text)
        return 0
    aio.write_owned_file(args.output, text)
    print(f"wrote {args.output}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="apc", description="Predictive Admittance Control for aerial robots, on Drake.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="simulate one scenario and write its results folder")
    _add_scenario_args(p)
    p.add_argument("--out", type=Path, help="results folder (default results/NAME_CONTROLLER)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--meshcat", action="store_true", help="show the run live in Meshcat")
    p.add_argument("--record", type=Path, metavar="FILE.html",
                   help="save a self-contained Meshcat recording of the run")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("compile", help="compile the kernels runs of these scenarios use, for "
                                       "both controllers, into the caches (the set-up "
                                       "step: a first run then starts at once)")
    p.add_argument("scenarios", type=Path, nargs="*", metavar="SCENARIO",
                   help="scenario YAML files (none: the package's defaults)")
    p.add_argument("--set", action="append", default=[], metavar="YAML",
                   help="override as a YAML snippet (repeatable), as for apc run")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_compile)

    p = sub.add_parser("sweep", help="the Fig. 5 impedance sweep (apparent mass x damping "
                                     "ratio) for both controllers, on Dask")
    _add_scenario_args(p)
    p.add_argument("--out", type=Path, help="results folder (default results/sweep_NAME)")
    p.add_argument("--mass-factors", type=_factors, default=(0.1, 1.0, 10.0),
                   metavar="F,F,...", help="apparent mass / robot mass (default 0.1,1,10)")
    p.add_argument("--damping-ratios", type=_factors, default=(0.5, 1.0, 1.5),
                   metavar="Z,Z,...", help="damping ratios (default 0.5,1,1.5)")
    p.add_argument("--field", choices=("translational", "rotational"),
                   default="translational",
                   help="the impedance swept: translational (eq. 11, the paper's) or "
                        "rotational (impedance.rotational; the mass factors are then factors "
                        "on the scenario's rotational apparent inertia)")
    _add_dask_args(p, keep_signals=False)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("montecarlo", help="paired PAC/SoTA runs on randomly mismatched "
                                          "robots (the scenario's uncertainty section)")
    _add_scenario_args(p)
    p.add_argument("--samples", type=_positive_int, required=True, help="paired samples")
    p.add_argument("--out", type=Path, help="results folder (default results/montecarlo_NAME)")
    p.add_argument("--sample", type=int, metavar="K",
                   help="run sample K alone, here, into OUT/rerun (reproduces its metrics)")
    _add_dask_args(p)
    p.set_defaults(func=cmd_montecarlo)

    p = sub.add_parser("grid", help="every combination of some scenario fields' values, "
                                    "for both controllers, on Dask (wall-study metrics)")
    _add_scenario_args(p)
    p.add_argument("--axis", action="append", required=True, metavar="'FIELD: [V, ...]'",
                   help="a scenario field and its values, as YAML; repeat for more axes "
                        "(e.g. --axis 'simulation.rotor_time_constant: [0.0, 0.04]')")
    p.add_argument("--controllers", type=_controllers, default=FEEDBACK_CONTROLLERS,
                   metavar="pac,sota", help="controllers to run per cell (default both)")
    p.add_argument("--out", type=Path, help="results folder (default results/grid_NAME)")
    _add_dask_args(p)
    p.set_defaults(func=cmd_grid)

    p = sub.add_parser("diagram", help="render the closed-loop diagram (Graphviz)")
    _add_scenario_args(p)
    p.add_argument("-o", "--output", required=True, help="output file: .svg, .png or .dot")
    p.add_argument("--depth", type=int, default=2,
                   help="subsystem depth to expand (1: station and controller as boxes)")
    p.add_argument("--station", action="store_true",
                   help="render the hexarotor station alone instead of the closed loop")
    p.set_defaults(func=cmd_diagram)

    p = sub.add_parser("report", help="write report.md for run, sweep, Monte Carlo or grid folders")
    p.add_argument("folders", nargs="+", type=Path, help="results folders")
    p.add_argument("--page", type=Path, metavar="FILE.md",
                   help="publish the (one) folder's report as this page, its figures copied "
                        "beside it (e.g. docs/results/wall_push.md)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("compare", help="wall runs side by side: Fig. 8 and 9 and a metrics "
                                       "table (compare.md)")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="results folders of wall runs (first: the reference for ratios)")
    p.add_argument("--out", type=Path, required=True, help="folder for the figures and page")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("capacity", help="allocation conditioning and push capacity of the robot")
    _add_scenario_args(p)
    p.set_defaults(func=cmd_capacity)

    p = sub.add_parser("fields", help="the scenario field reference (every field, its type, "
                                      "default, range and meaning), as Markdown")
    p.add_argument("-o", "--output", type=Path, metavar="FILE.md",
                   help="write it here (default: print it)")
    p.set_defaults(func=cmd_fields)

    from apc_drake.robot.cli import add_commands   # station, controller, live

    add_commands(sub, _add_scenario_args)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an exception so that folders being written are cleaned up."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv=None) -> int:
    signal.signal(signal.SIGTERM, _on_sigterm)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        threads.thread_count()
    except ValueError as exc:
        print(f"apc: {exc}", file=sys.stderr)
        return 2
    from apc_drake.io import OutputError

    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"apc: configuration error: {exc}", file=sys.stderr)
        return 2
    except (OutputError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        print(f"apc: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print("apc: interrupted; results folders being written were left as they were",
              file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


if __name__ == "__main__":
    sys.exit(main())
