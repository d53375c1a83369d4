"""``apc report``: one Markdown page per run or sweep folder, readable without Python."""

from __future__ import annotations

import json
from pathlib import Path

from apc_drake import io as aio


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def run_report(run_dir: Path) -> str:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    lines = [f"# Run report: {run_dir.name}", "", "## Metrics", "", "| metric | value |",
             "|---|---|"]
    for key in sorted(metrics):
        if key == "steady_windows":
            continue
        lines.append(f"| {key} | {_fmt(metrics[key])} |")
    windows = metrics.get("steady_windows") or []
    if windows:
        lines += ["", "## Steady windows (normal force)", "",
                  "| window (s) | mean (N) | std (N) | peak-to-peak (N) |", "|---|---|---|---|"]
        for w in windows:
            lines.append(f"| {w['start']:.1f} - {w['end']:.1f} | {w['normal_force_mean']:.4f} "
                         f"| {w['normal_force_std']:.4f} | {w['normal_force_peak_to_peak']:.4f} |")
    solve = run_dir / "solve_times.md"
    if solve.is_file():
        lines += ["", "## NMPC solve times (ms) and QP iterations", "", solve.read_text().strip()]
    pngs = sorted(run_dir.glob("*.png"))
    if pngs:
        lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.name})" for p in pngs]
    scenario = run_dir / "scenario.yaml"
    if scenario.is_file():
        lines += ["", "## Resolved scenario", "", "```yaml", scenario.read_text().strip(), "```"]
    return "\n".join(lines) + "\n"


def sweep_report(sweep_dir: Path) -> str:
    lines = [f"# Sweep report: {sweep_dir.name}", "", (sweep_dir / "summary.md").read_text().strip()]
    pngs = sorted(sweep_dir.glob("*.png"))
    if pngs:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in pngs]
    cells = sorted(d for d in sweep_dir.iterdir()
                   if (d / "metrics.json").is_file() and aio.is_complete(d))
    if cells:
        lines += ["", "## Runs", ""] + [f"- [{d.name}]({d.name}/report.md)" for d in cells]
    return "\n".join(lines) + "\n"


def write_report(folder) -> Path:
    """Write ``report.md`` into a run folder (with metrics.json) or a sweep folder (with
    summary.md, and a report for each of its runs).  Returns the page's path."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such results folder")
    if (folder / "summary.md").is_file():
        for d in folder.iterdir():
            if (d / "metrics.json").is_file() and aio.is_complete(d):
                aio.write_text(d / "report.md", run_report(d))
        text = sweep_report(folder)
    elif (folder / "metrics.json").is_file():
        if not aio.is_complete(folder):
            raise FileNotFoundError(
                f"{folder}: not a complete run folder (no {aio.COMPLETE_MARKER} marker: the "
                "run that wrote it was interrupted, or it predates the marker); run it again")
        text = run_report(folder)
    else:
        raise FileNotFoundError(f"{folder}: neither a run folder (metrics.json) nor a sweep "
                                "folder (summary.md)")
    path = folder / "report.md"
    aio.write_text(path, text)
    return path
