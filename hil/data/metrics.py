"""Performance indices of the paper (eq. 43-45) and two of ours (peak error, saturation).

Every function takes whole-run arrays, N samples x 3 (one row per control cycle):
e_x in metres, e1 in radians, tau in N m. N is "the number of the collected samples through
the whole trajectory" (section 5.2), so eq. 45, a plain sum over samples, grows with the
run length and the sample rate; `energy_per_s_nm` gives the rate-independent figure.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "MetricsError",
    "energy_nm",
    "energy_per_s_nm",
    "peak_error_mm",
    "rmse_j_deg",
    "rmse_x_mm",
    "saturated_fraction",
    "tracking_indices",
]


class MetricsError(ValueError):
    """An input array of the wrong shape or with non-finite values."""


def _as_n3(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MetricsError(f"{name} must be an N x 3 array, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise MetricsError(f"{name} is empty: a metric needs at least one sample")
    if not np.all(np.isfinite(arr)):
        raise MetricsError(f"{name} holds non-finite values (the run diverged?)")
    return arr


def rmse_x_mm(e_x: np.ndarray) -> float:
    """RMSE_x of eq. 43: sqrt(1/N sum_i (e_x^2 + e_y^2 + e_z^2)), e_x in m -> mm."""
    e = _as_n3(e_x, "e_x")
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))) * 1e3)


def rmse_j_deg(e1: np.ndarray) -> float:
    """RMSE_J of eq. 44: sqrt(1/N sum_i (e_q1^2 + e_q2^2 + e_q3^2)), e1 in rad -> deg."""
    e = _as_n3(e1, "e1")
    return float(np.degrees(np.sqrt(np.mean(np.sum(e * e, axis=1)))))


def energy_nm(tau: np.ndarray) -> float:
    """E_Gamma of eq. 45: sum over the 3 actuators and the N samples of |Gamma_i(j)| [N m]."""
    t = _as_n3(tau, "tau")
    return float(np.sum(np.abs(t)))


def energy_per_s_nm(tau: np.ndarray, dt: float) -> float:
    """E_Gamma per second of run: eq. 45 divided by the run length N dt [N m / s]."""
    if not dt > 0.0:
        raise MetricsError(f"dt must be > 0, got {dt!r}")
    t = _as_n3(tau, "tau")
    return float(np.sum(np.abs(t)) / (t.shape[0] * dt))


def peak_error_mm(e_x: np.ndarray) -> float:
    """Largest Cartesian error norm over the run [mm]."""
    e = _as_n3(e_x, "e_x")
    return float(np.sqrt(np.max(np.sum(e * e, axis=1))) * 1e3)


def saturated_fraction(tau_cmd: np.ndarray, limit_nm: float) -> float:
    """Fraction of cycles in which at least one joint's commanded torque exceeds the motor
    limit (so the drive delivered less than the controller asked for)."""
    if not limit_nm > 0.0:
        raise MetricsError(f"limit_nm must be > 0, got {limit_nm!r}")
    t = _as_n3(tau_cmd, "tau_cmd")
    return float(np.mean(np.any(np.abs(t) > limit_nm, axis=1)))


def tracking_indices(
    track: np.ndarray, limit_nm: float, dt_s: float, diagnostics: Any = ()
) -> dict[str, Any]:
    """The indices a tune scores, of a record's tracking rows (`hil.data.record` rows whose
    run state is track): RMSE_x, E_Gamma, chattering (sum |dtau| per second), saturation, and
    the largest |value| of each of the law's diagnostics as `<name>_max` (the (e2)max and
    (int e2)max of section 5.3.2). `{"failed": True, "reason": ...}` without two finite rows.
    One function for the direct loop, a rig run and a service's job, so that they score alike."""
    from hil.data.record import diag_field, diag_names

    if track.shape[0] < 2 or not np.all(np.isfinite(track["e_x"])):
        return {"failed": True, "reason": "no finite tracking samples"}
    tau = track["tau_applied_nm"]
    dur = track.shape[0] * dt_s
    out: dict[str, Any] = {
        "failed": False,
        "rmse_x_mm": rmse_x_mm(track["e_x"]),
        "energy_nm": energy_nm(tau),
        "chatter_nm_s": float(np.abs(np.diff(tau, axis=0)).sum() / dur),
        "saturated_fraction": saturated_fraction(track["tau_cmd_nm"], limit_nm),
    }
    for name in diag_names(diagnostics):
        v = np.abs(np.asarray(diag_field(track, diagnostics, name), dtype=np.float64))
        if np.isfinite(v).any():
            out[f"{name}_max"] = float(np.nanmax(v))
    return out
