"""Print the summary of a run record and write its plots (errors, torques, gains, timing)."""

from __future__ import annotations

import argparse

NAME = "report"
HELP = "summarise a run record (RUN.parquet) and write its plots"

PLOTS = ("errors", "torques", "diagnostics", "timing")  # diagnostics: when the law declares any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="the run record, RUN.parquet")
    parser.add_argument(
        "--out", metavar="DIR", help="folder for the PNG plots (default: next to the run file)"
    )
    parser.add_argument("--no-plots", action="store_true", help="print the summary only")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


def _law_text(meta: dict) -> str:
    law = meta.get("law") or {}
    name = law.get("name") or (meta.get("metadata") or {}).get("controller") or "?"
    gains = law.get("gains_in_force") or {}
    text = name + (" (" + ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}"
                                   for k, v in gains.items()) + ")" if gains else "")  # fmt: skip
    return text


def format_summary(summary: dict, meta: dict) -> str:
    """The human-readable summary printed by `hil report`."""
    t = summary["timing"]
    n = summary["cycles"]
    lines = [
        f"run {meta.get('run_id')}: {n} cycles, end reason: {meta.get('end_reason')}",
        f"  law {_law_text(meta)}",
        f"  started {meta.get('start_time_utc')}, software {meta.get('software_version')}"
        + (f" ({meta['git_describe']})" if meta.get("git_describe") else ""),
        f"  RMSE_x   {_fmt(summary.get('rmse_x_mm'), '.4f')} mm   (eq. 43, "
        f"{summary['metrics_cycles']} {summary['metrics_scope']} cycles)",
        f"  RMSE_J   {_fmt(summary.get('rmse_j_deg'), '.4f')} deg  (eq. 44)",
        f"  E_Gamma  {_fmt(summary.get('e_gamma_nm'), '.1f')} N m  (eq. 45, applied torque)",
        "  timing [us]     median       p99       max",
    ]
    for key, label in (("period_s", "period"), ("lateness_s", "lateness"), ("compute_s", "compute")):
        s = t[key]
        lines.append(
            f"    {label:<10} {_fmt(s['median_us'], '9.1f')} {_fmt(s['p99_us'], '9.1f')} "
            f"{_fmt(s['max_us'], '9.1f')}"
        )
    lines.append(f"  missed deadlines {t['missed']} ({t['missed_pct']:.3f} %)")
    for err in summary.get("metrics_errors", []):
        lines.append(f"  note: {err}")
    return "\n".join(lines)


def _envelope(x, y, max_points: int = 20_000):
    """Min/max decimation: a long run keeps its spikes in a plot of max_points points."""
    import numpy as np

    n = y.shape[0]
    if n <= max_points:
        return x, y
    k = int(np.ceil(n / (max_points // 2)))
    m = n // k
    yb = y[: m * k].reshape(m, k)
    xb = x[: m * k].reshape(m, k)[:, 0]
    xs = np.repeat(xb, 2)
    ys = np.empty(2 * m, dtype=y.dtype)
    ys[0::2] = yb.min(axis=1)
    ys[1::2] = yb.max(axis=1)
    return xs, ys


# Phases as bands, colour per run state (hil.data.record.RUN_STATE_*); the controller's
# phases are left white.
PHASE_COLOR = {
    "enable": "0.80",
    "stopping": "tab:red",
    "ramp_down": "0.90",
    "disable": "0.65",
}


def controller_ran(run_state):
    """Bool mask: the cycles where the controller computed the torque (approach, track, hold)."""
    import numpy as np

    from hil.data.record import RUN_STATE_APPROACH, RUN_STATE_HOLD, RUN_STATE_TRACK

    return np.isin(run_state, (RUN_STATE_APPROACH, RUN_STATE_TRACK, RUN_STATE_HOLD))


def phase_segments(t, run_state) -> list[tuple[str, float, float]]:
    """(phase name, t start, t end) for each run of equal run_state, in order."""
    import numpy as np

    from hil.data.record import RUN_STATE_NAMES

    n = len(run_state)
    if n == 0:
        return []
    starts = np.flatnonzero(np.r_[True, np.diff(run_state.astype(np.int64)) != 0])
    ends = np.r_[starts[1:], n]
    out = []
    for a, b in zip(starts, ends, strict=True):
        name = RUN_STATE_NAMES.get(int(run_state[a]), str(int(run_state[a])))
        out.append((name, float(t[a]), float(t[b - 1])))
    return out


def shade_phases(ax, t, run_state) -> None:
    """Bands over the phases where the controller did not run, labelled once each (legend);
    the controller's own phases are marked by a thin line at their start, with their name."""
    seen = set()
    for name, a, b in phase_segments(t, run_state):
        if name in PHASE_COLOR:
            label = None if name in seen else f"{name} (no controller)"
            seen.add(name)
            ax.axvspan(a, b, color=PHASE_COLOR[name], alpha=0.35, lw=0, label=label)
        else:
            ax.axvline(a, color="0.4", lw=0.6, ls=":")
            ax.text(a, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7, va="top", color="0.3")


def write_plots(records, meta: dict, out_dir, stem: str) -> list:
    """Write STEM_errors/torques/diagnostics/timing.png into out_dir (diagnostics: one panel per
    diagnostic of the run's law, when it declares any); return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = records["t_s"]
    paths = []
    title = f"{stem} ({meta.get('end_reason')})"

    def save(fig, name):
        p = out_dir / f"{stem}_{name}.png"
        fig.suptitle(f"{title}: {name}")
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i, ax_name in enumerate("xyz"):
        axes[0].plot(*_envelope(t, records["e_x"][:, i] * 1e3), lw=0.7, label=f"e_{ax_name}")
    axes[0].set_ylabel("Cartesian error [mm]")
    for i in range(3):
        axes[1].plot(*_envelope(t, np.degrees(records["e1"][:, i])), lw=0.7, label=f"e_q{i + 1}")
    axes[1].set_ylabel("joint error [deg]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        shade_phases(ax, t, records["run_state"])
        ax.legend(loc="upper right", fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
    save(fig, "errors")

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(*_envelope(t, records["tau_cmd_nm"][:, i]), lw=0.7, label="commanded")
        ax.plot(*_envelope(t, records["tau_applied_nm"][:, i]), lw=0.7, label="applied")
        ax.set_ylabel(f"tau_{i + 1} [N m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    save(fig, "torques")

    # One panel per diagnostic the run's law declares (its gains first: the paper's Figs 9-10
    # for the RISE laws), drawn only where the law ran: elsewhere the record holds NaN (older
    # records 0, which plotted as a line read as K_s+1 = 0).
    from hil.data.runlog import diagnostics_of
    from hil.science.report import JOINT_LINE

    ran = controller_ran(records["run_state"])
    decl = sorted(diagnostics_of(meta), key=lambda d: d.get("role") != "gain")
    if decl:
        fig, axes = plt.subplots(
            len(decl), 1, figsize=(10, 2.2 + 1.9 * len(decl)), sharex=True, squeeze=False
        )
        index = {d["name"]: i for i, d in enumerate(diagnostics_of(meta))}
        for ax, d in zip(axes[:, 0], decl, strict=True):
            values = records["diag"][:, index[d["name"]]]
            for i in range(3):
                g = np.where(ran, values[:, i], np.nan)
                ax.plot(*_envelope(t, g), label=f"joint {i + 1}", **JOINT_LINE[i])
            unit = d.get("unit") or "1"
            ax.set_ylabel(f"{d['name']} [{unit}]", fontsize=8)
            if d.get("help"):
                ax.set_title(d["help"], fontsize=8, loc="left")
            shade_phases(ax, t, records["run_state"])
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=7, ncol=2)
        axes[-1, 0].set_xlabel("t [s]")
        save(fig, "diagnostics")

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    cyc = records["cycle"].astype(np.float64)
    axes[0, 0].plot(*_envelope(cyc[1:], records["period_s"][1:] * 1e3), lw=0.5)
    axes[0, 0].set_ylabel("period [ms]")
    axes[0, 1].plot(*_envelope(cyc, records["lateness_s"] * 1e6), lw=0.5, color="C1")
    axes[0, 1].set_ylabel("lateness [us]")
    axes[1, 0].plot(*_envelope(cyc, records["compute_s"] * 1e6), lw=0.5, color="C2")
    axes[1, 0].set_ylabel("compute [us]")
    missed = np.flatnonzero(records["missed"])
    if missed.size:
        axes[0, 1].plot(cyc[missed], records["lateness_s"][missed] * 1e6, "rx", ms=4, label="missed")
        axes[0, 1].legend(fontsize=8)
    for ax in (axes[0, 0], axes[0, 1], axes[1, 0]):
        ax.set_xlabel("cycle")
        ax.grid(alpha=0.3)
    late_us = records["lateness_s"] * 1e6
    late_us = late_us[np.isfinite(late_us)]
    if late_us.size:
        axes[1, 1].hist(np.clip(late_us, 0, None), bins=100, log=True, color="C1")
    axes[1, 1].set_xlabel("lateness [us]")
    axes[1, 1].set_ylabel("cycles")
    save(fig, "timing")
    return paths


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from hil.cli import CliError
    from hil.data.runlog import LIVE_SUFFIX, RunLogError, live_writer_pid, read_run, summarize

    if str(args.run).endswith(LIVE_SUFFIX) and Path(args.run).is_file():
        pid = live_writer_pid(args.run)
        if pid is not None:
            raise CliError(
                f"{args.run}: the live record of a run still being written (process {pid}); "
                "report its RUN.parquet once the run has ended"
            )
        raise CliError(
            f"{args.run}: this is the live record of a killed run, not a run file: "
            f"`hil recover {args.run}` turns its complete rows into a RUN.parquet to report"
        )
    try:
        records, meta = read_run(args.run)
    except RunLogError as exc:
        raise CliError(str(exc)) from exc
    if records.shape[0] == 0:
        raise CliError(f"{args.run}: the run record holds no cycles (end reason: "
                       f"{meta.get('end_reason')})")  # fmt: skip
    summary = summarize(records)
    if args.json:
        print(json.dumps({"run_id": meta.get("run_id"), "end_reason": meta.get("end_reason"),
                          **summary}, indent=2))  # fmt: skip
    else:
        print(format_summary(summary, meta))
    if not args.no_plots:
        run_path = Path(args.run)
        out = Path(args.out) if args.out else run_path.parent
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CliError(f"cannot create the output folder {out}: {exc.strerror}") from exc
        stem = run_path.name.removesuffix(".parquet")
        paths = write_plots(records, meta, out, stem)
        if not args.json:
            print("plots: " + ", ".join(str(p) for p in paths))
    return 0
