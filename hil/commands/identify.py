"""Identify the plant from run records (hil.science.identify): the inertial parameters of eq. 41
(actuator inertia, rear-arm and forearm masses, plate load and payload; lumped or rod
forearms), per-joint viscous, Coulomb (and Stribeck where the data support it) friction,
torque offsets and the drives' current-loop lag, each with its 95 % interval.

Writes DIR/plant.toml ([robot], [emulator] payload_kg and [emulator.plant], the keys of a rig
config), DIR/identify.json, DIR/report.md with plots of the measured and predicted torques,
the residuals and the parameters with their intervals. Exit code 2 on bad input (a killed
run's live record, records of different rigs or robots, a record without the fields needed,
data that excite nothing).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

NAME = "identify"
HELP = "identify the plant (masses, inertia, friction, current-loop lag) from run records"

# [robot] keys that are geometry or limits (never identified): runs must agree on them
GEOMETRY_KEYS = (
    "rear_arm_length_m",
    "forearm_length_m",
    "base_radius_m",
    "plate_radius_m",
    "gravity_mps2",
)


SCALES = {"kg m2": 1e-3, "kg": 0.05, "N m s/rad": 0.05, "N m": 0.05, "s": 1e-3}  # for the plot


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN.parquet", help="run records of one rig")
    parser.add_argument("--out", required=True, help="folder for plant.toml, identify.json, report.md")
    parser.add_argument("--forearm", default="auto", choices=("auto", "lumped", "rod"))
    parser.add_argument("--stribeck", default="auto", choices=("auto", "on", "off"))
    parser.add_argument("--cutoff-hz", type=float, default=None, help="zero-phase low pass (default 60 Hz)")
    parser.add_argument("--no-lag", action="store_true", help="keep the configured current-loop lag")


def _load(path: str) -> tuple[Any, dict]:
    """(rows, metadata) of one record; CliError naming the problem and the way out."""
    import numpy as np

    from hil.cli import CliError
    from hil.data import runlog
    from hil.science.identify import FIELDS_NEEDED

    p = Path(path)
    live = p.name.endswith(".live.npy") or p.name.endswith(".live.json")
    if not live and not p.exists():
        stem = p.name.removesuffix(".parquet")
        cand = p.with_name(stem + ".live.npy")
        if cand.exists():
            raise CliError(
                f"{p}: no such record, but {cand.name} is there: the run was killed; "
                f"`hil recover {cand}` turns it into {p.name}"
            )
    if live:
        npy = p if p.name.endswith(".npy") else p.with_name(p.name.removesuffix(".json") + ".npy")
        raise CliError(
            f"{p}: the live record of a run that did not finish (killed); "
            f"`hil recover {npy}` turns it into a .parquet record, then identify that"
        )
    try:
        return runlog.read_run(p)
    except runlog.RunLogError as exc:
        if "columns missing" not in str(exc) and "schema version" not in str(exc):
            raise CliError(str(exc)) from None
        first = exc
    # another schema of the record: identification needs only a few of its fields
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(p)
        meta = json.loads((pf.schema_arrow.metadata or {})[runlog.META_KEY])
    except Exception:
        raise CliError(str(first)) from None
    names = set(pf.schema_arrow.names)

    def cols(f: str) -> list[str]:
        return [f] if f in ("run_state",) else [f"{f}_{i}" for i in range(3)]

    missing = [f for f in FIELDS_NEEDED if not all(c in names for c in cols(f))]
    if missing:
        raise CliError(
            f"{p}: the record lacks the field(s) identification needs: {', '.join(missing)} "
            f"(needed: {', '.join(FIELDS_NEEDED)})"
        )
    table = pf.read(columns=[c for f in FIELDS_NEEDED for c in cols(f)])
    dt = np.dtype([("run_state", np.int8)] + [(f, np.float64, (3,)) for f in FIELDS_NEEDED[1:]])
    rows = np.zeros(table.num_rows, dtype=dt)
    rows["run_state"] = table.column("run_state").to_numpy()
    for f in FIELDS_NEEDED[1:]:
        for i in range(3):
            rows[f][:, i] = table.column(f"{f}_{i}").to_numpy()
    return rows, meta


def _config_of(meta: dict) -> dict:
    cfg = meta.get("config")
    if isinstance(cfg, str):
        try:
            cfg = json.loads(cfg)
        except ValueError:
            cfg = None
    return cfg if isinstance(cfg, dict) else {}


def _robot_and_plant(cfg: dict) -> tuple[Any, Any, float]:
    from hil import config as cfgmod
    from hil.robot.model import DeltaParams
    from hil.robot.plant import PlantOptions

    def given(t: Any) -> dict:  # the record's config as JSON: None stands for "unset"
        return {k: v for k, v in (t or {}).items() if v is not None}

    robot = cfgmod.load_section(DeltaParams, given(cfg.get("robot")), "robot")
    plant_t = given((cfg.get("emulator") or {}).get("plant"))
    plant = cfgmod.load_section(PlantOptions, plant_t, "emulator.plant")
    period = float((cfg.get("loop") or {}).get("period_s", 1e-3))
    return robot, plant, period


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def plant_toml(result: Any, runs: list[str]) -> str:
    """[robot], [emulator] payload_kg, [emulator.robot] and [emulator.plant] of the identified
    plant."""
    from dataclasses import fields

    p = result.params
    po = result.plant_options
    kept = set(result.not_identifiable)
    lines = [
        "# The plant identified by `hil identify` from:",
        *[f"#   {r}" for r in runs],
        "# Merge these sections into a rig config (sim-target, hil run, hil tune --config).",
        "# [robot]: the masses and the inertia identified; geometry as the records' config.",
    ]
    if result.forearm == "lumped":
        lines.append("# Lumped forearms: forearm_mass_kg and forearm_elbow_share are the configured ones.")
    if kept:
        lines.append("# Not identifiable from these records (configured values kept):")
        lines.append(f"#   {', '.join(sorted(kept))}")
    lines.append("[robot]")
    for f in fields(p):
        lines.append(f"{f.name} = {_toml_value(getattr(p, f.name))}")
    lines += [
        "",
        "# The emulator's robot: the same identified parameters ([emulator.robot]), carrying this",
        "# payload ([emulator] payload_kg): a twin of the robot the records come from.",
        "[emulator]",
        f"payload_kg = {_toml_value(p.payload_kg)}",
        "",
        "[emulator.robot]",
    ]
    for f in fields(p):
        lines.append(f"{f.name} = {_toml_value(getattr(p, f.name))}")
    lines += [
        "",
        "[emulator.plant]",
        f"forearm = {_toml_value(po.forearm)}",
    ]
    friction = (
        "viscous_nms",
        "coulomb_nm",
        "coulomb_smoothing_radps",
        "stribeck_nm",
        "stribeck_velocity_radps",
    )
    for name in friction:
        lines.append(f"{name} = {_toml_value(getattr(po, name))}")
    lines.append(f"current_loop_lag_s = {_toml_value(po.current_loop_lag_s)}")
    return "\n".join(lines) + "\n"


def result_json(result: Any, runs: list[str]) -> dict:
    params = {
        nm: {"value": e["value"], "ci95": e["ci95"], "unit": e["unit"]} for nm, e in result.parameters.items()
    }
    return {
        "parameters": params,
        "condition_number": result.condition_number if math.isfinite(result.condition_number) else None,
        "runs": runs,
        "residual_rms_nm": [x if math.isfinite(x) else None for x in result.residual_rms_nm],
    }


def _plots(result: Any, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = []
    m, pr = result.measured, result.predicted
    n = m.shape[0]
    k = np.arange(n)
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(k, m[:, j], lw=0.8, label="measured (filtered)")
        ax.plot(k, pr[:, j], lw=0.8, ls="--", label="predicted (identified model)")
        ax.set_ylabel(f"tau_{j + 1} [N m]")
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("sample (filtered, decimated)")
    fig.suptitle("Measured and predicted joint torque")
    fig.tight_layout()
    fig.savefig(out / "torque.png", dpi=110)
    plt.close(fig)
    files.append("torque.png")
    fig, axes = plt.subplots(3, 1, figsize=(10, 6), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(k, m[:, j] - pr[:, j], lw=0.6)
        ax.set_ylabel(f"r_{j + 1} [N m]")
    axes[-1].set_xlabel("sample (filtered, decimated)")
    fig.suptitle("Torque residuals (measured - predicted)")
    fig.tight_layout()
    fig.savefig(out / "residuals.png", dpi=110)
    plt.close(fig)
    files.append("residuals.png")
    names = [nm for nm, e in result.parameters.items() if e["value"] is not None]
    fig, ax = plt.subplots(figsize=(10, 0.35 * len(names) + 1.5))
    for i, nm in enumerate(names):
        e = result.parameters[nm]
        v = e["value"]
        lo, hi = e["ci95"]
        s = max(abs(v), SCALES.get(e["unit"], 1e-12))  # offsets, friction near 0: a typical size
        ax.errorbar([v / s], [i], xerr=[[(v - lo) / s], [(hi - v) / s]], fmt="o", capsize=3)
        ax.text(
            max(hi / s, 1.0) + 0.02, i, f"{v:.4g} {e['unit']} [{lo:.3g}, {hi:.3g}]", va="center", fontsize=7
        )
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_xlim(-1.2, 2.2)
    ax.axvline(0.0, color="0.8", lw=0.8)
    ax.set_xlabel("value / max(|value|, typical size) with the 95 % interval")
    ax.set_title("Identified parameters")
    fig.tight_layout()
    fig.savefig(out / "parameters.png", dpi=110)
    plt.close(fig)
    files.append("parameters.png")
    return files


def report_md(result: Any, runs: list[str], figures: list[str]) -> str:
    lines = [
        "# Plant identification",
        "",
        "Runs: " + ", ".join(f"`{r}`" for r in runs),
        "",
        f"Forearm model: **{result.forearm}**. Equations used: {result.n_samples}. "
        f"Condition number of the column-scaled regressor: {result.condition_number:.4g}. "
        "Residual RMS per joint [N m]: " + ", ".join(f"{x:.4g}" for x in result.residual_rms_nm) + ".",
        "",
        "| parameter | value | 95 % interval | unit |",
        "|---|---|---|---|",
    ]
    for nm, e in result.parameters.items():
        if e["value"] is None:
            lines.append(f"| {nm} | not identifiable | | {e['unit']} |")
        else:
            lo, hi = e["ci95"]
            lines.append(f"| {nm} | {e['value']:.6g} | [{lo:.6g}, {hi:.6g}] | {e['unit']} |")
    lines += ["", "## Notes", ""] + [f"- {n}" for n in result.notes]
    lines += [
        "",
        "Method: eq. 41 written linear in its parameters (hil.science.identify), q and qd "
        "zero-phase low-passed, qdd by central differences of the filtered qd, parallel "
        "filtering and decimation of regressor and torque, weighted least squares (a weight per "
        "joint), bounded for physical consistency, the current-loop lag by a bounded scalar "
        "search (variable projection); intervals from the Jacobian in (theta, lag) with a "
        "Newey-West covariance.",
        "",
    ]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from hil.cli import CliError, check_out_dir
    from hil.science import identify as idf

    out = check_out_dir(args.out)
    loaded = [(r, *_load(r)) for r in args.runs]
    # one rig, one robot
    ident = []
    for path, _rows, meta in loaded:
        cfg = _config_of(meta)
        rig = (cfg.get("rig") or {}).get("name") or meta.get("rig")
        robot = cfg.get("robot") or {}
        ident.append((path, rig, tuple((k, robot.get(k)) for k in GEOMETRY_KEYS)))
    rigs = {i[1] for i in ident}
    geoms = {i[2] for i in ident}
    if len(rigs) > 1 or len(geoms) > 1:
        detail = "; ".join(f"{p}: rig {r!r}, robot {dict(g)}" for p, r, g in ident)
        raise CliError(f"records of different rigs or robots cannot be identified together: {detail}")
    try:
        robot, plant, period = _robot_and_plant(_config_of(loaded[0][2]))
    except Exception as exc:  # ConfigError and the like: the record's config is not ours
        raise CliError(f"{loaded[0][0]}: its configuration cannot be read: {exc}") from None
    runs = [idf.Run(rows, period, Path(path).name) for path, rows, _m in loaded]
    kw: dict[str, Any] = {"forearm": args.forearm, "stribeck": args.stribeck, "identify_lag": not args.no_lag}
    if args.cutoff_hz is not None:
        kw["cutoff_hz"] = args.cutoff_hz
    try:
        res = idf.identify(runs, robot, plant, idf.IdentifyOptions(**kw))
    except idf.IdentifyError as exc:
        raise CliError(str(exc)) from None
    names = [str(Path(r)) for r in args.runs]
    (out / "plant.toml").write_text(plant_toml(res, names))
    (out / "identify.json").write_text(json.dumps(result_json(res, names), indent=2) + "\n")
    figs = _plots(res, out)
    (out / "report.md").write_text(report_md(res, names, figs))
    for nm, e in res.parameters.items():
        if e["value"] is None:
            print(f"  {nm:24s} not identifiable ({e['unit']})")
        else:
            half = 0.5 * (e["ci95"][1] - e["ci95"][0])
            print(f"  {nm:24s} {e['value']:.6g} +- {half:.2g} {e['unit']}")
    for n in res.notes:
        print(f"hil identify: {n}")
    cond = res.condition_number
    print(f"condition number {cond:.4g}" if math.isfinite(cond) else "condition number inf")
    print(f"wrote {out / 'plant.toml'}, {out / 'identify.json'}, {out / 'report.md'}")
    return 0
