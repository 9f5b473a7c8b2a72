"""A sensitivity map of the paper's unstated assumptions: the scenario-2 improvement of
TVF-RISE over RISE (Table 2 gains, 225 g at 7.5 G, two cycles after a 0.5 s hold as in
`hil experiment paper`) as a function of each assumption, one at a time around the defaults:

- the path height z_m (the paper gives none; the experiments use -0.40 m);
- the base and plate radii R, r (DeltaParams.base_radius_m, plate_radius_m: assumed);
- the share of each forearm's mass lumped at the elbow (DeltaParams.forearm_elbow_share);
- the forearm model (PlantOptions.forearm: lumped halves or uniform rods);
- the transport delay: the loop's one period plus 0, 1, 2 extra periods.

improvement_pct = 100 (RMSE_x(RISE) - RMSE_x(TVF-RISE)) / RMSE_x(RISE); None when a run
fails (the plant leaves its range).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from hil.science.tune import Scenario, evaluate, table2_gains

__all__ = ["AXES", "BASE", "plot_sensitivity", "run_sensitivity"]

BASE = Scenario(7.5, 0.225, cycles=2, hold_s=0.5)
# The paper's claim is about its two laws with Table 2's gains; any two laws may be mapped.
CONTROLLERS = ("rise", "tvf_rise")

# axis -> (unit, values, how a value changes the scenario)
AXES: dict[str, tuple[str, list[Any]]] = {
    "z_m": ("m", [-0.36, -0.38, -0.40, -0.42, -0.44, -0.46]),
    "base_radius_m": ("m", [0.08, 0.09, 0.10, 0.11, 0.12]),
    "plate_radius_m": ("m", [0.025, 0.030, 0.035, 0.040, 0.045]),
    "forearm_elbow_share": ("1", [0.25, 0.5, 2.0 / 3.0, 0.75]),
    "forearm": ("model", ["lumped", "rod"]),
    "transport_delay_ms": ("ms", [1, 2, 3]),
}


def _scenario(axis: str, v: Any) -> Scenario:
    if axis == "z_m":
        return dataclasses.replace(BASE, z_m=v)
    if axis in ("base_radius_m", "plate_radius_m"):
        return dataclasses.replace(BASE, params={axis: v})
    if axis == "forearm_elbow_share":
        return dataclasses.replace(BASE, forearm_elbow_share=v)
    if axis == "forearm":
        return dataclasses.replace(BASE, plant={"forearm": v})
    if axis == "transport_delay_ms":
        return dataclasses.replace(BASE, extra_delay_cycles=round(v / (BASE.dt_s * 1e3)) - 1)
    raise KeyError(axis)


def _point(item: tuple) -> dict[str, Any]:
    axis, v = item[:2]
    pair = item[2] if len(item) > 2 else CONTROLLERS
    sc = _scenario(axis, v)
    out: dict[str, Any] = {}
    for c in pair:
        try:
            r = evaluate(c, table2_gains(c), sc)
        except Exception as exc:  # a geometry whose path leaves the workspace, say
            r = {"failed": True, "reason": f"{type(exc).__name__}: {exc}"}
        out[c] = None if r.get("failed") else r["rmse_x_mm"]
        out[f"{c}_saturated_fraction"] = None if r.get("failed") else r["saturated_fraction"]
        if r.get("failed"):
            out[f"{c}_reason"] = r.get("reason")
    a, b = out[pair[0]], out[pair[1]]
    out["improvement_pct"] = None if a is None or b is None else 100.0 * (a - b) / a
    return out


def run_sensitivity(workers: int = 2, controllers: tuple[str, str] = CONTROLLERS) -> dict[str, Any]:
    from hil.science.tune import EvalPool

    items = [(axis, v, tuple(controllers)) for axis, (_u, vals) in AXES.items() for v in vals]
    with EvalPool(workers) as pool:
        pts = pool.map(_point, items)  # in order: the same map with any number of workers
    doc: dict[str, Any] = {
        "base": BASE.as_dict(),
        "controllers": list(controllers),
        "gains": {c: table2_gains(c) for c in controllers},
    }
    axes: dict[str, Any] = {}
    for (axis, v, _pair), p in zip(items, pts, strict=True):
        a = axes.setdefault(axis, {"unit": AXES[axis][0], "values": [], "improvement_pct": [], "points": []})
        a["values"].append(v)
        a["improvement_pct"].append(p["improvement_pct"])
        a["points"].append(p)
    doc["axes"] = axes
    return doc


def plot_sensitivity(doc: dict[str, Any], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = doc["axes"]
    fig, axs = plt.subplots(2, 3, figsize=(11, 6))
    for ax, (name, a) in zip(axs.flat, axes.items(), strict=False):
        xs = [str(v) if isinstance(v, str) else v for v in a["values"]]
        ys = [float("nan") if y is None else y for y in a["improvement_pct"]]
        if all(isinstance(v, str) for v in a["values"]):
            ax.bar(xs, ys)
        else:
            ax.plot(xs, ys, "o-")
            span = (max(xs) - min(xs)) or 1.0
            ax.set_xlim(min(xs) - 0.08 * span, max(xs) + 0.08 * span)  # failed points stay in view
        for x, y, p in zip(xs, a["improvement_pct"], a["points"], strict=True):
            if y is None:
                pair = doc.get("controllers", CONTROLLERS)
                who = " and ".join(c.replace("_", "-").upper() for c in pair if p[c] is None)
                ax.annotate(f"{who}\nfailed", (x, 0), ha="center", fontsize=7, color="r")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{name} [{a['unit']}]", fontsize=9)
        ax.set_ylabel("improvement %", fontsize=8)
    a, b = doc.get("controllers", CONTROLLERS)
    fig.suptitle(f"scenario 2 (7.5 G, 225 g), default (Table 2) gains: {b} improvement over {a} in RMSE_x")
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p
