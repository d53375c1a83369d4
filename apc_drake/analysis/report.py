"""``apc report``: one Markdown page per run or sweep folder, readable without Python."""

from __future__ import annotations

import json
from pathlib import Path

from apc_drake import io as aio
from apc_drake.provenance import stamp


def folder_provenance(folder) -> dict | None:
    """The provenance of a results folder: its own ``provenance.json`` or, for a study,
    its runs' (one level or two below); None when none was recorded.  A study whose runs
    came from different code or machines says so (``mixed``: the distinct records)."""
    folder = Path(folder)
    own = folder / "provenance.json"
    paths = [own] if own.is_file() else (sorted(folder.glob("*/provenance.json"))
                                         or sorted(folder.glob("*/*/provenance.json")))
    records = []
    for path in paths:
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if record not in records:
            records.append(record)
    if not records:
        return None
    if len(records) == 1:
        return records[0]
    return {"mixed": records}


def stamped(text: str, folder) -> str:
    """``text`` (a Markdown page) with the provenance stamp of ``folder`` under its title."""
    p = folder_provenance(folder)
    if p and "mixed" in p:
        line = ("Produced by several code versions or machines: "
                + " / ".join(stamp(r) for r in p["mixed"]))
    else:
        line = stamp(p)
    head, _, rest = text.partition("\n")
    if not head.startswith("#"):
        return line + "\n\n" + text
    return head + "\n\n" + line + "\n" + rest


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
    aio.write_text(path, stamped(text, folder))
    return path


def report_text(folder) -> str:
    """The stamped page of any results folder, as ``apc report`` writes it: a run, a
    sweep, a grid or a Monte Carlo study (for those two, their table)."""
    folder = Path(folder)
    if (folder / "grid.json").is_file() and (folder / "grid.md").is_file():
        return stamped((folder / "grid.md").read_text(), folder)
    if (folder / "montecarlo.json").is_file():
        return stamped((folder / "summary.md").read_text(), folder)
    if (folder / "compare.md").is_file():
        return (folder / "compare.md").read_text()     # stamped when it was written
    return write_report(folder).read_text()


def write_page(folder, page) -> Path:
    """Publish the report of ``folder`` as the page ``page`` (a ``.md`` file outside the
    folder, e.g. in ``docs/results/``): the figures it shows are copied beside it into
    ``<page stem>/`` and its links follow them.  Every file is written as apc's own
    (:func:`apc_drake.io.write_owned_file`), so a page or figure someone edited is never
    overwritten."""
    import re

    folder, page = Path(folder), Path(page)
    text = report_text(folder)
    figures = page.parent / page.stem
    copies = {}
    for name in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", text):
        source = folder / name
        if source.is_file():
            copies[name] = (source, figures / Path(name).name)
    for _, target in copies.values():
        aio.check_output_file(target)
    aio.check_output_file(page)
    for name, (source, target) in copies.items():
        target.parent.mkdir(parents=True, exist_ok=True)
        aio.write_owned_file(target, source.read_bytes())
        text = text.replace(f"]({name})", f"]({page.stem}/{target.name})")
    text = re.sub(r"\]\(([^)/]+)/report\.md\)", r"](\1)", text)   # run pages stay in the folder
    aio.write_owned_file(page, text)
    return page


WALL_ROWS = (("first contact (s)", "first_contact_time"),
             ("contact losses after first contact", "contact_losses"),
             ("time out of contact after first contact (s)", "contact_loss_duration"),
             ("peak normal force (N)", "peak_force"),
             ("max pitch (deg)", "max_pitch_deg"),
             ("time at a thrust limit", "thrust_saturated_fraction"),
             ("time at a thrust or thrust-rate limit", "any_limit_fraction"),
             ("failed QPs", "qp_failures"), ("inaccurate QPs", "qp_inaccurate"),
             ("crashed", "crashed"), ("crash reason", "crash_reason"),
             ("crash time (s)", "crash_time"))


def _window(metrics: dict, i: int):
    windows = metrics.get("steady_windows") or []
    return windows[i] if i < len(windows) else None


def _compare_stamp(run_dirs) -> str:
    records = []
    for d in run_dirs:
        p = folder_provenance(d)
        if p not in records:
            records.append(p)
    return " / ".join(stamp(p) for p in records)


def compare_report(run_dirs, out_dir) -> Path:
    """``apc compare``: wall runs (results folders with signals) side by side: Fig. 8 and
    Fig. 9 in one figure each (``fig8_side_by_side.png``, ``fig9_side_by_side.png``) and
    ``compare.md``, a table of the wall metrics per run with, per steady window, the
    normal-force mean / std / peak-to-peak and each run's std over the first run's.
    Returns the page's path."""
    from apc_drake.analysis.plots import plot_wall_side_by_side
    from apc_drake.analysis.signals import load_signals
    from apc_drake.config import ConfigError, load_scenario

    runs, metrics = [], []
    for d in map(Path, run_dirs):
        for name in ("scenario.yaml", "metrics.json", "signals.npz"):
            if not (d / name).is_file():
                raise ConfigError(f"{d}: not a run folder with signals (no {name}); "
                                  "`apc run` writes one, `apc grid --keep-signals` too", str(d))
        scenario = load_scenario(d / "scenario.yaml")
        if not scenario.wall.enabled:
            raise ConfigError(f"{d}: not a wall run (wall.enabled is false)", str(d))
        runs.append((f"{d.name} ({scenario.controller})", scenario,
                     load_signals(d / "signals.npz")))
        metrics.append(json.loads((d / "metrics.json").read_text()))
    out_dir = aio.claim_folder(out_dir, "compare")
    pngs = plot_wall_side_by_side(runs, out_dir)
    labels = [label for label, _, _ in runs]
    lines = ["# Wall runs side by side", "", "| | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(runs)]
    for title, key in WALL_ROWS:
        values = []
        for m in metrics:
            v = m.get(key)
            if key.endswith("_fraction") and isinstance(v, float):
                v = f"{100 * v:.1f} %"
            values.append("-" if v is None else _fmt(v))
        lines.append(f"| {title} | " + " | ".join(values) + " |")
    n_windows = max(len(m.get("steady_windows") or []) for m in metrics)
    for i in range(n_windows):
        ws = [_window(m, i) for m in metrics]
        first = next((w for w in ws if w), None)
        span = f"{first['start']:.1f}-{first['end']:.1f} s" if first else f"window {i + 1}"
        lines.append(f"| steady force {span}: mean / std / p2p (N) | " + " | ".join(
            f"{w['normal_force_mean']:.3f} / {w['normal_force_std']:.4f} / "
            f"{w['normal_force_peak_to_peak']:.3f}" if w else "-" for w in ws) + " |")
        base = ws[0]["normal_force_std"] if ws[0] else None
        lines.append(f"| std / first run's, {span} | " + " | ".join(
            f"{w['normal_force_std'] / base:.2f}" if (w and base) else "-" for w in ws) + " |")
    lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in pngs]
    page = out_dir / "compare.md"
    lines.insert(1, "")
    lines.insert(2, _compare_stamp(run_dirs))
    aio.write_text(page, "\n".join(lines) + "\n")
    return page
