"""The command-line parts of the robot interface: ``apc station``, ``apc controller``
and ``apc live`` (added to the ``apc`` parser by :func:`add_commands`)."""

from __future__ import annotations

import sys
from pathlib import Path

from apc_drake.config import load_scenario
from apc_drake.robot import interface as itf


def _load(args, checks):
    return load_scenario(args.scenario, overrides=args.set, checks=checks)


def _print_metrics(m: dict, keys) -> None:
    for k in keys:
        if k not in m:
            continue
        v = m[k]
        print(f"  {k:32s} {v:.6g}" if isinstance(v, float) else f"  {k:32s} {v}")


def cmd_station(args) -> int:
    from apc_drake.robot.station import check_station_scenario, run_station

    scenario = _load(args, check_station_scenario)
    out = args.out or Path("results") / f"{scenario.name}_{scenario.controller}_station"
    try:
        itf.check_url(args.lcm)
        result = run_station(scenario, args.lcm, out_dir=out, progress=not args.quiet)
    except (ValueError, TimeoutError) as exc:
        print(f"apc: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) else 3
    print(f"results in {out}")
    _print_metrics(result.metrics, (
        "e_p_rms_window", "e_v_rms_window", "e_p_rms", "e_v_rms",
        "interface_latency_ms_median", "interface_latency_ms_p99", "interface_latency_ms_max",
        "interface_commands_expected", "interface_commands_accepted",
        "interface_commands_missing", "interface_commands_late", "interface_commands_refused",
        "interface_failsafe", "interface_failsafe_time", "realtime_factor", "crashed"))
    return 0


def cmd_controller(args) -> int:
    from apc_drake.robot.controller import run_controller
    from apc_drake.robot.station import check_station_scenario

    scenario = _load(args, check_station_scenario)
    out = args.out or Path("results") / f"{scenario.name}_{scenario.controller}_controller"
    try:
        itf.check_url(args.lcm)
        metrics, status = run_controller(scenario, args.lcm, out_dir=out,
                                         progress=not args.quiet)
    except ValueError as exc:
        print(f"apc: {exc}", file=sys.stderr)
        return 2
    print(f"results in {out}")
    _print_metrics(metrics, ("exit_reason", "commands_sent", "safe_commands",
                             "messages_missing", "messages_late", "messages_out_of_order",
                             "messages_malformed", "solve_ms_median", "solve_ms_p99"))
    if status:
        print(f"apc: controller stopped: {metrics['exit_reason']}", file=sys.stderr)
    return status


def cmd_live(args) -> int:
    from apc_drake.robot.live import run_live
    from apc_drake.scenarios.run import check_scenario

    scenario = _load(args, check_scenario)
    result = run_live(scenario, out_dir=args.out, record=args.record,
                      duration=args.duration, progress=not args.quiet,
                      port=args.port, force=args.force)
    if args.out:
        print(f"results in {args.out}")
    if args.record:
        print(f"Meshcat recording in {args.record}")
    _print_metrics(result.metrics, ("sim_time", "realtime_factor", "crashed"))
    return 0


def _force(text: str) -> tuple:
    import argparse
    import math

    from apc_drake.robot.live import MAX_FORCE

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_FORCE for v in values):
        raise argparse.ArgumentTypeError(f"needs three numbers within +-{MAX_FORCE:g} N, "
                                         f"got {text!r}")
    return values


def add_commands(sub, add_scenario_args) -> None:
    """Add ``station``, ``controller`` and ``live`` to the ``apc`` subcommands ``sub``;
    ``add_scenario_args`` adds the SCENARIO and ``--set`` arguments."""
    lcm_help = (f"LCM URL of the robot interface (default {itf.DEFAULT_URL}; ttl=0 keeps it "
                "on this machine)")
    p = sub.add_parser("station", help="the simulated robot at real time, speaking the "
                                       "robot interface over LCM (docs/robot_interface.md)")
    add_scenario_args(p)
    p.add_argument("--lcm", default=itf.DEFAULT_URL, metavar="URL", help=lcm_help)
    p.add_argument("--out", type=Path,
                   help="results folder (default results/NAME_CONTROLLER_station)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_station)

    p = sub.add_parser("controller", help="the estimator and the controller as their own "
                                          "process on the robot interface")
    add_scenario_args(p)
    p.add_argument("--lcm", default=itf.DEFAULT_URL, metavar="URL", help=lcm_help)
    p.add_argument("--out", type=Path,
                   help="results folder (default results/NAME_CONTROLLER_controller)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser("live", help="the closed loop at real time in Meshcat: push the tool, "
                                    "change the impedance")
    add_scenario_args(p)
    p.add_argument("--out", type=Path, help="write the run as a results folder here")
    p.add_argument("--record", type=Path, metavar="FILE.html",
                   help="save a self-contained Meshcat recording of the run")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many simulated seconds (default: until Stop)")
    p.add_argument("--port", type=int, default=None, help="Meshcat port (default: any free)")
    p.add_argument("--force", type=_force, default=(0.0, 0.0, 0.0), metavar="FX,FY,FZ",
                   help="starting value of the force sliders (N, on the tool tip, in W)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_live)
