"""The paper-experiments report: PNG figures like the paper's and a markdown page.

Inputs are what `hil.science.experiments.run_paper` produces: the results document (the content of
results.json) and the cycle records (`hil.data.record.CYCLE_DTYPE`) of the two scenario runs.
Figures use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PAPER", "write_figures", "write_markdown"]

# The paper's Tables 3 and 4 (scenario 1: 2.5 G, no payload; scenario 2: 7.5 G, 225 g).
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "nominal": {
        "rise": {"rmse_x_mm": 0.993, "rmse_j_deg": 0.2341},
        "tvf_rise": {"rmse_x_mm": 0.8129, "rmse_j_deg": 0.192},
        "improvement_pct": {"rmse_x_mm": 18.1, "rmse_j_deg": 18.0},
    },
    "payload_high_speed": {
        "rise": {"rmse_x_mm": 5.3985, "rmse_j_deg": 1.2577, "energy_nm": 1.7692e4},
        "tvf_rise": {"rmse_x_mm": 3.7542, "rmse_j_deg": 0.9012, "energy_nm": 1.4318e4},
        "improvement_pct": {"rmse_x_mm": 30.5, "rmse_j_deg": 28.3, "energy_nm": 19.1},
    },
}

LABEL = {"rise": "RISE", "tvf_rise": "TVF-RISE", "pd": "PD"}
COLOR = {"rise": "tab:blue", "tvf_rise": "tab:red", "pd": "tab:gray"}
SCENARIO_TITLE = {
    "nominal": "Scenario 1: nominal (no payload, 2.5 G)",
    "payload_high_speed": "Scenario 2: 225 g payload, 7.5 G",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def write_text_atomic(path: os.PathLike | str, text: str) -> Path:
    """Write `text` to `path` so that a reader (or an interrupted writer: Ctrl-C, a kill)
    finds either the old file or the whole new one, never a part: a temp file beside it,
    fsync'ed, then os.replace. The temp file is removed if anything fails. Returns the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


HOLD_LABEL = "hold at the start (before tracking)"

# One style per joint, told apart where the lines coincide (joints 2 and 3 of a symmetric
# path carry the same gains: joint 3's line used to hide joint 2's): joint 2 wide and pale
# underneath, joint 3 dashed on top of it.
JOINT_LINE = (
    {"color": "tab:blue", "ls": "-", "lw": 0.8, "zorder": 3},
    {"color": "tab:orange", "ls": "-", "lw": 2.6, "alpha": 0.55, "zorder": 2},
    {"color": "tab:green", "ls": (0, (4, 2)), "lw": 1.0, "zorder": 4},
)
JOINT_MARKER = (
    {"color": "tab:blue", "marker": ".", "ms": 1.2, "ls": "none", "zorder": 3},
    {"color": "tab:orange", "marker": "o", "ms": 3.0, "alpha": 0.35, "ls": "none", "zorder": 2},
    {"color": "tab:green", "marker": "x", "ms": 1.6, "ls": "none", "zorder": 4},
)


def _shade_hold(ax, rec: np.ndarray) -> None:
    """Grey band over the cycles before tracking (the hold at the start point), labelled for
    the legend."""
    from hil.data.record import RUN_STATE_TRACK

    track = np.flatnonzero(rec["run_state"] == RUN_STATE_TRACK)
    if track.size and track[0] > 0:
        ax.axvspan(rec["t_s"][0], rec["t_s"][track[0]], color="0.85", alpha=0.5, lw=0, label=HOLD_LABEL)


def _min_span(ax, span: float) -> None:
    """Widen the y range to at least `span` (a zero-mean 1e-13 signal is no error)."""
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        c = 0.5 * (lo + hi)
        ax.set_ylim(c - span / 2, c + span / 2)


def _fig_path_3d(recs: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    plt = _plt()
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    first = next(iter(recs.values()))
    xd = first["x_d"] * 1e3
    ax.plot(xd[:, 0], xd[:, 1], xd[:, 2], "k--", lw=1.2, label="reference")
    for name, rec in recs.items():
        x = rec["x"] * 1e3
        ax.plot(x[:, 0], x[:, 1], x[:, 2], color=COLOR[name], lw=0.8, label=LABEL[name])
    # Equal scales on the three axes: a planar path must not be blown up along its normal.
    pts = np.concatenate([xd] + [rec["x"] * 1e3 for rec in recs.values()])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = 0.5 * float(np.max(hi - lo)) * 1.05
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), 0.5 * (lo + hi), strict=True):
        setter(c - half, c + half)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    return _save(fig, path)


def _fig_reference(rec: np.ndarray, title: str, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    t = rec["t_s"]
    for j, ax in enumerate(axes):
        ax.plot(t, rec["x_d"][:, j] * 1e3, "k")
        ax.set_ylabel(f"{'xyz'[j]}_d [mm]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def _fig_errors(recs: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for name, rec in recs.items():
        t = rec["t_s"]
        for j in range(3):
            axes[j, 0].plot(t, rec["e_x"][:, j] * 1e3, color=COLOR[name], lw=0.7, label=LABEL[name])
            axes[j, 1].plot(t, np.degrees(rec["e1"][:, j]), color=COLOR[name], lw=0.7, label=LABEL[name])
    for j in range(3):
        axes[j, 0].set_ylabel(f"e_{'xyz'[j]} [mm]")
        axes[j, 1].set_ylabel(f"e_q{j + 1} [deg]")
        for ax in axes[j]:
            ax.grid(alpha=0.3)
            _min_span(ax, 0.01)
            _shade_hold(ax, next(iter(recs.values())))
    axes[0, 0].set_title("Cartesian tracking errors")
    axes[0, 1].set_title("joint tracking errors")
    axes[0, 0].legend(loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _fig_torques(recs: Mapping[str, np.ndarray], limit_nm: float, title: str, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for name, rec in recs.items():
        for j in range(3):
            axes[j].plot(
                rec["t_s"], rec["tau_applied_nm"][:, j], color=COLOR[name], lw=0.7, label=LABEL[name]
            )
    for j, ax in enumerate(axes):
        _shade_hold(ax, next(iter(recs.values())))
        ax.axhline(limit_nm, color="k", ls=":", lw=0.8)
        ax.axhline(-limit_nm, color="k", ls=":", lw=0.8)
        ax.set_ylabel(f"Γ{j + 1} [N m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(f"{title} (dotted: ±{limit_nm:g} N m motor limit)")
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def gain_figure(
    rec: np.ndarray,
    field: str,
    arg_field: str,
    ylabel: str,
    xlabel: str,
    curve: tuple[np.ndarray, np.ndarray] | None,
    title: str,
):
    """Paper Figs 9/10/13/14 as a matplotlib figure (not saved): one distinct style per joint, the
    hold band labelled."""
    plt = _plt()
    fig, (ax_t, ax_a) = plt.subplots(1, 2, figsize=(12, 4.2))
    t = rec["t_s"]
    for j in range(3):
        ax_t.plot(t, rec[field][:, j], label=f"joint {j + 1}", **JOINT_LINE[j])
        ax_a.plot(rec[arg_field][:, j], rec[field][:, j], label=f"joint {j + 1}", **JOINT_MARKER[j])
    if curve is not None:
        ax_a.plot(curve[0], curve[1], "k-", lw=0.8, label="eq. 19")
    _shade_hold(ax_t, rec)
    ax_t.set_xlabel("t [s]")
    ax_t.set_ylabel(ylabel)
    ax_t.set_title("(a) versus time")
    ax_a.set_xlabel(xlabel)
    ax_a.set_ylabel(ylabel)
    ax_a.set_title("(b) versus its argument")
    for ax in (ax_t, ax_a):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", markerscale=3)
    fig.suptitle(title)
    return fig


def _fig_sweep(sweep: list[dict[str, Any]], payload_kg: float, title: str, path: Path) -> Path:
    """Paper Figs 15-16: RMSE_x against the operating acceleration, grouped bars."""
    plt = _plt()
    rows = [r for r in sweep if math.isclose(r["payload_kg"], payload_kg, abs_tol=1e-9)]
    accels = sorted({r["accel_g"] for r in rows})
    ctrls = [c for c in ("rise", "tvf_rise") if any(r["controller"] == c for r in rows)]
    width = 0.8 / max(len(ctrls), 1)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    x = np.arange(len(accels))
    for i, c in enumerate(ctrls):
        vals = [
            next((r["rmse_x_mm"] for r in rows if r["controller"] == c and r["accel_g"] == a), np.nan)
            for a in accels
        ]
        bars = ax.bar(x + (i - (len(ctrls) - 1) / 2) * width, vals, width, color=COLOR[c], label=LABEL[c])
        ax.bar_label(bars, fmt="%.3g", fontsize=8)
    ax.set_xticks(x, [f"{a:g} G" for a in accels])
    ax.set_xlabel("operating acceleration")
    ax.set_ylabel("RMSE_x [mm]")
    ax.set_title(title)
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def write_figures(
    results: Mapping[str, Any],
    records: Mapping[str, Mapping[str, np.ndarray]],
    out_dir: Path,
) -> dict[str, str]:
    """All PNG figures; returns {figure key: file name} (names relative to out_dir)."""
    from hil.control.laws.tvf_rise import TVFRISEGains, alpha2_gain, ks_gain

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figs: dict[str, str] = {}
    meta = results.get("meta", {})
    limit = float(meta.get("torque_limit_nm", 23.0))
    tvf_gains = TVFRISEGains(**meta["gains"]["tvf_rise"]) if "gains" in meta else TVFRISEGains()
    for scen, recs in records.items():
        tag = "s1" if scen == "nominal" else "s2"
        title = SCENARIO_TITLE.get(scen, scen)
        if scen == "nominal":
            first = next(iter(recs.values()))
            figs["reference"] = _fig_reference(
                first, "Desired Cartesian trajectory (paper Fig. 6)", out_dir / "reference_xyz.png"
            ).name
        figs[f"{tag}_path"] = _fig_path_3d(recs, f"{title}: 3D path", out_dir / f"{tag}_path_3d.png").name
        figs[f"{tag}_errors"] = _fig_errors(
            recs, f"{title}: tracking errors", out_dir / f"{tag}_errors.png"
        ).name
        figs[f"{tag}_torques"] = _fig_torques(
            recs, limit, f"{title}: input torques", out_dir / f"{tag}_torques.png"
        ).name
        if "tvf_rise" in recs:
            rec = recs["tvf_rise"]
            e2max = max(float(np.abs(rec["diag_e2"]).max()), 2 * tvf_gains.delta1)
            e2 = np.linspace(-e2max, e2max, 801)
            s_max = max(float(np.abs(rec["diag_int_e2"]).max()), 2 * tvf_gains.delta2)
            s = np.linspace(-s_max, s_max, 801)
            # paper Figs 9/10/13/14: (a) the gain against time, (b) against its argument
            figs[f"{tag}_gain_ks"] = _save(gain_figure(
                rec, "diag_gain_ks", "diag_e2", "K_s(.) + 1", "e2 [rad/s]",
                (e2, ks_gain(e2, tvf_gains) + 1.0),
                f"{title}: nonlinear gain K_s(.)+1 (paper Fig. {9 if tag == 's1' else 13})",
            ), out_dir / f"{tag}_gain_ks.png").name  # fmt: skip
            figs[f"{tag}_gain_alpha"] = _save(gain_figure(
                rec, "diag_gain_alpha", "diag_int_e2", "(k_s0 + 1) α2(.)", "∫e2 [rad]",
                (s, (tvf_gains.ks0 + 1.0) * alpha2_gain(s, tvf_gains)),
                f"{title}: nonlinear gain (k_s0+1)α2(.) (paper Fig. {10 if tag == 's1' else 14})",
            ), out_dir / f"{tag}_gain_alpha.png").name  # fmt: skip
    sweep = list(results.get("sweep", []))
    if sweep:
        payloads = sorted({r["payload_kg"] for r in sweep})
        for pk in payloads:
            key = "sweep_no_payload" if pk == 0 else "sweep_payload"
            label = "no payload (paper Fig. 15)" if pk == 0 else f"payload {pk * 1e3:g} g (paper Fig. 16)"
            figs[key] = _fig_sweep(sweep, pk, f"RMSE_x vs acceleration, {label}", out_dir / f"{key}.png").name
    return figs


# --------------------------------------------------------------------------- markdown


def _f(v: float | None, nd: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if abs(v) >= 1e4:
        return f"{v:.4g}".replace("e+0", "e").replace("e+", "e")
    return f"{v:.{nd}g}"


def _fp(v: float | None) -> str:
    """A figure of the paper, digits as printed there."""
    if v is None:
        return "–"
    if abs(v) >= 1e4:
        m, e = f"{v:.4e}".split("e")
        return f"{m}e{int(e)}"
    return f"{v:.5g}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:.1f} %"


def _table(scen: str, res: Mapping[str, Any], metrics: list[tuple[str, str]]) -> list[str]:
    paper = PAPER[scen]
    head = "| | " + " | ".join(f"{label} ours | {label} paper" for _, label in metrics) + " |"
    sep = "|---|" + "---|---|" * len(metrics)
    lines = [head, sep]
    for c, name in (("rise", "Original RISE"), ("tvf_rise", "New time-varying feedback RISE")):
        cells = [f"{_f(res[c][k])} | {_fp(paper[c].get(k))}" for k, _ in metrics]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = [
        f"{_pct(res['improvement_pct'].get(k))} | {_pct(paper['improvement_pct'].get(k))}" for k, _ in metrics
    ]
    lines.append("| Improvements | " + " | ".join(cells) + " |")
    return lines


def _sweep_table(sweep: list[dict[str, Any]], extra: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| accel [G] | payload [g] | peak speed [m/s] | RISE RMSE_x [mm] | TVF-RISE RMSE_x [mm] "
        "| improvement | RISE RMSE_J [deg] | TVF-RISE RMSE_J [deg] | RISE E_Γ [N m] "
        "| TVF-RISE E_Γ [N m] | saturated cycles RISE / TVF |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keyed = {(r["accel_g"], r["payload_kg"], r["controller"]): r for r in sweep}
    ex = {(r["accel_g"], r["payload_kg"], r["controller"]): r for r in extra}
    for pk in sorted({r["payload_kg"] for r in sweep}):
        for a in sorted({r["accel_g"] for r in sweep}):
            r, t = keyed.get((a, pk, "rise")), keyed.get((a, pk, "tvf_rise"))
            if r is None or t is None:
                continue
            ok = r["rmse_x_mm"] is not None and t["rmse_x_mm"] is not None
            imp = _pct(100.0 * (r["rmse_x_mm"] - t["rmse_x_mm"]) / r["rmse_x_mm"]) if ok else "–"
            er, et = ex.get((a, pk, "rise"), {}), ex.get((a, pk, "tvf_rise"), {})
            sat = "–"
            if er.get("saturated_fraction") is not None and et.get("saturated_fraction") is not None:
                sat = f"{100 * er['saturated_fraction']:.1f} % / {100 * et['saturated_fraction']:.1f} %"
            cells = [
                f"{a:g}",
                f"{pk * 1e3:g}",
                _f(er.get("peak_speed_mps"), 3),
                _f(r["rmse_x_mm"]),
                _f(t["rmse_x_mm"]),
                imp,
                _f(r["rmse_j_deg"]),
                _f(t["rmse_j_deg"]),
                _f(r["energy_nm"]),
                _f(t["energy_nm"]),
                sat,
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _ablation_table(ablation: Mapping[str, list[dict[str, Any]]]) -> list[str]:
    lines = [
        "| scenario | variant | RMSE_x [mm] | RMSE_J [deg] | E_Γ [N m] | vs RISE (RMSE_x) |",
        "|---|---|---|---|---|---|",
    ]
    for scen, rows in ablation.items():
        base = rows[0]["rmse_x_mm"] if rows else None
        for r in rows:
            rel = (
                "–"
                if base is None or r["rmse_x_mm"] is None
                else _pct(100.0 * (base - r["rmse_x_mm"]) / base)
            )
            cells = [scen, r["label"], _f(r["rmse_x_mm"]), _f(r["rmse_j_deg"]), _f(r["energy_nm"]), rel]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _sensitivity_table(sens: Mapping[str, Mapping[str, Any]]) -> list[str]:
    what = {"realistic": "friction and noise ('realistic' preset)"}
    for key in sens:
        if key.startswith("elbow_share="):
            what[key] = f"forearm mass share at the elbow {key.split('=', 1)[1]}"
        if key == "hold_s=0":
            what[key] = "no hold before tracking (start at t0 with u(0) = 0, gravity not yet held)"
    lines = [
        "| check | scenario | RISE RMSE_x [mm] | TVF-RISE RMSE_x [mm] | improvement RMSE_x "
        "| improvement E_Γ |",
        "|---|---|---|---|---|---|",
    ]
    for key, d in sens.items():
        for scen, e in d.items():
            if "rise" not in e or "tvf_rise" not in e:
                continue
            imp = e.get("improvement_pct", {})
            cells = [
                what.get(key, key),
                scen,
                _f(e["rise"]["rmse_x_mm"]),
                _f(e["tvf_rise"]["rmse_x_mm"]),
                _pct(imp.get("rmse_x_mm")),
                _pct(imp.get("energy_nm")),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


# The report's figures in the order shown: (key in write_figures' result, caption).
FIGURE_CAPTIONS = [
    ("reference", "Desired trajectory (paper Figs 5-6)"),
    ("s1_path", "Scenario 1: 3D path"),
    ("s1_errors", "Scenario 1: tracking errors (paper Fig. 7)"),
    ("s1_torques", "Scenario 1: input torques (paper Fig. 8)"),
    ("s1_gain_ks", "Scenario 1: K_s(.)+1 (paper Fig. 9)"),
    ("s1_gain_alpha", "Scenario 1: (k_s0+1) α2(.) (paper Fig. 10)"),
    ("s2_path", "Scenario 2: 3D path"),
    ("s2_errors", "Scenario 2: tracking errors (paper Fig. 11)"),
    ("s2_torques", "Scenario 2: input torques (paper Fig. 12)"),
    ("s2_gain_ks", "Scenario 2: K_s(.)+1 (paper Fig. 13)"),
    ("s2_gain_alpha", "Scenario 2: (k_s0+1) α2(.) (paper Fig. 14)"),
    ("sweep_no_payload", "RMSE_x vs acceleration, no payload (paper Fig. 15)"),
    ("sweep_payload", "RMSE_x vs acceleration, 225 g (paper Fig. 16)"),
]


def _md_intro(meta: Mapping[str, Any], findings: list[str] | None) -> list[str]:
    """The title, the command that made the report, what it measures, the findings."""
    L: list[str] = ["# The paper's experiments, reproduced in simulation", ""]
    if "command" in meta:
        L += [f"Produced by `{meta['command']}` (delta-hil {meta.get('version', '?')}).", ""]
    L += [
        "Everything below is measured on our simulated Delta robot (a rigid-body model with the",
        "paper's Table 1 values), not on the EPFL robot of the paper: the two sets of figures are",
        "comparable in their trends, not in their absolute values. The assumptions are listed at",
        "the end, and `results.json` beside this file holds every number quoted here.",
        "",
    ]
    if findings:
        L += ["## Findings", ""] + [f"- {f}" for f in findings] + [""]
    return L


def _md_paper_tables(sc: Mapping[str, Any]) -> list[str]:
    """Tables 3 and 4: ours beside the paper's."""
    L = ["## Table 3. Scenario 1: nominal case (no payload, 2.5 G)", ""]
    L += _table("nominal", sc["nominal"], [("rmse_x_mm", "RMSE_x [mm]"), ("rmse_j_deg", "RMSE_J [deg]")])
    L += [""]
    L += ["## Table 4. Scenario 2: 225 g payload, 7.5 G", ""]
    L += _table(
        "payload_high_speed",
        sc["payload_high_speed"],
        [("rmse_x_mm", "RMSE_x [mm]"), ("rmse_j_deg", "RMSE_J [deg]"), ("energy_nm", "E_Γ [N m]")],
    )
    return [*L, ""]


def _md_further_indices(sc: Mapping[str, Any], meta: Mapping[str, Any]) -> list[str]:
    """Extra indices, not in the paper's tables."""
    L = [
        "### Further indices (ours)",
        "",
        "| scenario | controller | peak error [mm] | saturated cycles | E_Γ [N m] | E_Γ per second [N m/s] |",
        "|---|---|---|---|---|---|",
    ]
    extra = meta.get("scenario_extra", {})
    for scen in ("nominal", "payload_high_speed"):
        for c in ("rise", "tvf_rise"):
            r = sc[scen][c]
            eps = extra.get(scen, {}).get(c, {}).get("energy_per_s_nm")
            L.append(
                f"| {scen} | {LABEL[c]} | {_f(r['peak_error_mm'])} | {100 * r['saturated_fraction']:.2f} % | "
                f"{_f(r['energy_nm'])} | {_f(eps)} |"
            )
    return [*L, ""]


def _md_energy_note(sc: Mapping[str, Any], meta: Mapping[str, Any]) -> list[str]:
    """Why E_Γ (eq. 45) depends on the run length, and the paper's figure at our torque level."""
    run = meta.get("run", {})
    if not run:
        return []
    L = [
        "### About E_Γ (eq. 45) and the run length",
        "",
        "E_Γ is a plain sum of |Γ_i(j)| over the three actuators and the N samples of a run, so it",
        "grows with the run length and the sample rate. The paper does not state its run length.",
        f"Ours: {run.get('n_samples_note', '')}",
    ]
    extra = meta.get("scenario_extra", {})
    pe = PAPER["payload_high_speed"]
    for c in ("rise", "tvf_rise"):
        ours = sc["payload_high_speed"][c]
        eps = extra.get("payload_high_speed", {}).get(c, {}).get("energy_per_s_nm")
        if eps:
            e_paper = pe[c]["energy_nm"]
            mean_tau = eps * meta.get("dt_s", 1e-3) / 3
            L.append(
                f"- {LABEL[c]}: ours {ours['energy_nm']:.5g} N m. The paper's {e_paper:.5g} N m would be "
                f"{e_paper / eps:.2f} s of run at our torque level ({eps:.4g} N m per second of run, a "
                f"mean |Γ| of {mean_tau:.3g} N m per motor)."
            )
    return [
        *L,
        "",
        "The ratio between the controllers (the improvement line of Table 4) does not depend on",
        "the run length as long as both runs have the same length, which ours do.",
        "",
    ]


def _md_sweep(results: Mapping[str, Any], meta: Mapping[str, Any]) -> list[str]:
    L = ["## Sweep: RMSE against the operating acceleration (paper section 5.7)", ""]
    L += _sweep_table(list(results.get("sweep", [])), list(meta.get("sweep_extra", [])))
    return [*L, ""]


def _md_ablation(results: Mapping[str, Any]) -> list[str]:
    if not results.get("ablation"):
        return []
    L = [
        "## Ablation (ours): where does the TVF-RISE advantage come from?",
        "",
        "The Table 2 gain sets differ in more than the nonlinear gains: the TVF-RISE also has",
        "alpha1 = 450 (RISE: 360) and beta = 2 (RISE: 1.5). The middle rows separate the parts.",
        "",
    ]
    return [*L, *_ablation_table(results["ablation"]), ""]


def _md_sensitivity(results: Mapping[str, Any]) -> list[str]:
    if not results.get("sensitivity"):
        return []
    L = ["## Sensitivity (ours): the two scenarios under other assumptions", ""]
    return [*L, *_sensitivity_table(results["sensitivity"]), ""]


def _md_assumptions(meta: Mapping[str, Any]) -> list[str]:
    assumptions = meta.get("assumptions", [])
    if not assumptions:
        return []
    return ["## Assumptions (stated plainly)", "", *[f"- {a}" for a in assumptions], ""]


def _md_figures(figures: Mapping[str, str]) -> list[str]:
    if not figures:
        return []
    L = ["## Figures", ""]
    for key, caption in FIGURE_CAPTIONS:
        if key in figures:
            L += [f"### {caption}", "", f"![{caption}]({figures[key]})", ""]
    return L


def write_markdown(
    results: Mapping[str, Any],
    figures: Mapping[str, str],
    out_dir: Path,
    findings: list[str] | None = None,
) -> Path:
    """DIR/report.md: Tables 3 and 4 beside the paper's, the sweep, the assumptions, figures."""
    meta = results.get("meta", {})
    sc = results["scenarios"]
    sections = [
        _md_intro(meta, findings),
        _md_paper_tables(sc),
        _md_further_indices(sc, meta),
        _md_energy_note(sc, meta),
        _md_sweep(results, meta),
        _md_ablation(results),
        _md_sensitivity(results),
        _md_assumptions(meta),
        _md_figures(figures),
    ]
    text = "\n".join(line for section in sections for line in section) + "\n"
    return write_text_atomic(Path(out_dir) / "report.md", text)
