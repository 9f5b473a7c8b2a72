"""Automatic tuning of RISE and TVF-RISE following the paper's procedures (section 5.3).

Each numbered step of 5.3.1 (RISE) and 5.3.2 (TVF-RISE) is a `Stage`: the gains it fixes,
the gains it moves (with their search ranges), where it starts (the previous stage's best,
evaluated as the first trial) and its stopping rule (a share of the trial budget, and no
improvement for `patience` trials). A stage's search is an Optuna study (TPE for one or two
gains, CMA-ES for more; a gain that an earlier stage tuned is searched within a factor REFINE
of its best, so CMA-ES's initial mean, the centre of the log range, is that best), one study
per stage in the same storage, so the whole procedure is resumable and can be shared by several processes.

Objective (the same in every stage, so stages compare; "weighed as steps 4 and 7 weigh them":
tracking first, then a smoother input and no saturation):

    J = RMSE_x [mm] * (1 + W_CHATTER * C / C_0 + W_SAT * s)

with C = total variation of the applied torque per second of tracking, sum over the three
joints of |tau_k - tau_k-1| / T [N m/s], C_0 the same for Table 2's gains on the same scenario
(so the chattering term is 1 W_CHATTER at the paper's level), and s the fraction of tracking
cycles where a motor saturates. A trial whose run fails (the plant leaves its range, a
supervisor stop on a rig, a guard) is told to Optuna as FAIL.

The TVF-RISE step 4 is a computation, not a search: delta1 and delta2 are half of the
(e2)max and (∫e2)max of the best trial so far (the controller's diagnostics e2 and int_e2,
over the tracking cycles). Step 6 repeats steps 4 and 5 once.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "OBJECTIVE_FORMULA",
    "SCENARIOS",
    "Scenario",
    "Stage",
    "TuneError",
    "TuneOptions",
    "evaluate",
    "objective_value",
    "run_worker",
    "stages_for",
    "summarize",
    "tune",
]

W_CHATTER = 0.1
W_SAT = 10.0
REST_QD_RAD_S = 0.05  # a rig trial ends "at rest" below this joint speed
SETTLE_S = 2.0  # else wait this long before the next trial
REFINE = 3.0  # a gain tuned again moves within [best / REFINE, best * REFINE]
OBJECTIVE_FORMULA = (
    f"J = RMSE_x_mm * (1 + {W_CHATTER} * C / C0 + {W_SAT} * s); C = sum_joints sum_k |tau_k - tau_k-1| / T "
    "[N m/s] over the tracking cycles (total variation of the applied torque per second), C0 = C of "
    "Table 2's gains on the same scenario, s = saturated fraction of the tracking cycles; failed run: FAIL"
)


class TuneError(ValueError):
    """Bad tuning options (controller, scenario, budget, storage)."""


@dataclass(frozen=True)
class Scenario:
    """One operating point of a trial: one pick-and-place cycle (go and return) after a hold."""

    accel_g: float
    payload_kg: float
    z_m: float = -0.40
    forearm_elbow_share: float = 0.5
    plant: dict[str, Any] = field(default_factory=dict)  # extra PlantOptions fields
    params: dict[str, Any] = field(default_factory=dict)  # extra DeltaParams fields
    cycles: int = 1
    hold_s: float = 0.2
    dwell_s: float = 0.10
    dt_s: float = 1e-3
    seed: int = 0
    q0_offset_rad: float = 0.0  # initial pose offset from the path's first point (all joints)
    extra_delay_cycles: int = 0  # transport delay beyond the loop's one period (sim.SimOptions)

    def as_dict(self) -> dict[str, Any]:
        return {
            "accel_g": self.accel_g,
            "payload_kg": self.payload_kg,
            "z_m": self.z_m,
            "forearm_elbow_share": self.forearm_elbow_share,
            "plant": dict(self.plant),
            "params": dict(self.params),
            "cycles": self.cycles,
            "hold_s": self.hold_s,
            "seed": self.seed,
            "q0_offset_rad": self.q0_offset_rad,
            "extra_delay_cycles": self.extra_delay_cycles,
        }


# The paper's scenarios (section 5.4): 1 nominal, 2 payload at high speed.
SCENARIOS: dict[str, Scenario] = {
    "nominal": Scenario(2.5, 0.0),
    "payload_high_speed": Scenario(7.5, 0.225),
}


# The training set of `hil experiment fair` (and `hil tune --scenario train`): a trial is one
# run on each, its indices averaged (maxima for (e2)max and (int e2)max).
SCENARIO_SETS: dict[str, tuple[Scenario, ...]] = {
    "train": (Scenario(2.5, 0.0), Scenario(7.5, 0.225), Scenario(5.0, 0.1, z_m=-0.42)),
}


def scenarios_for(name: str) -> tuple[Scenario, ...]:
    if name in SCENARIOS:
        return (SCENARIOS[name],)
    if name in SCENARIO_SETS:
        return SCENARIO_SETS[name]
    raise TuneError(f"unknown scenario {name!r}; choose one of {sorted(SCENARIOS) + sorted(SCENARIO_SETS)}")


@dataclass(frozen=True)
class Stage:
    """One step of the procedure. `moves`: gain -> (lo, hi, log); `sets`: fixed gains set at
    this step; `share`: share of the trial budget; `derive`: a computed step (TVF-RISE 4)."""

    name: str
    step: str
    text: str
    moves: dict[str, tuple[float, float, bool]] = field(default_factory=dict)
    sets: dict[str, float] = field(default_factory=dict)
    share: float = 0.0
    derive: str | None = None
    start: dict[str, float] = field(default_factory=dict)  # start values (else previous best)


# alpha2 (alpha20) searched above 1/2: the RISE analysis needs alpha2 > 1/2 (section 2, after
# eq. 14); step 1 sets it to 0 for steps 1-2 only, as the paper does.


def _around(lo: float, hi: float) -> tuple[float, float, bool]:
    return (lo, hi, True)


def stages_for(kind: str) -> list[Stage]:
    """The stages of section 5.3.1 (rise) or 5.3.2 (tvf_rise)."""
    # 5.3.2 step 5, run again as step 6: the exponents within the paper's intervals, and the
    # compromise with k_s0 and alpha20.
    step5 = {
        "eps1": (0.5, 1.0, False),
        "eps2": (1.0, 1.5, False),
        "ks0": _around(0.01, 20.0),
        "alpha20": (0.5, 30.0, True),
    }
    if kind == "rise":
        return [
            Stage("s1", "5.3.1 (1)", "set alpha2 = 0 and beta = 0", sets={"alpha2": 0.0, "beta": 0.0}),
            Stage(
                "s2",
                "5.3.1 (2)",
                "tune alpha1 and k_s as a PD (kp = alpha1 (k_s+1), kd = k_s+1)",
                moves={"alpha1": _around(20.0, 3000.0), "ks": _around(0.01, 20.0)},
                share=0.35,
            ),
            Stage(
                "s3",
                "5.3.1 (3)",
                "increase alpha2, modifying again alpha1 and k_s",
                moves={
                    "alpha2": (0.5, 30.0, True),
                    "alpha1": _around(20.0, 3000.0),
                    "ks": _around(0.01, 20.0),
                },
                share=0.40,
                start={"alpha2": 0.66},
            ),
            Stage(
                "s4",
                "5.3.1 (4)",
                "increase beta for a less chattering input and a better index",
                moves={"beta": (0.0, 30.0, False)},
                share=0.25,
            ),
        ]
    if kind == "tvf_rise":
        return [
            Stage(
                "s1",
                "5.3.2 (1)",
                "eps1 = eps2 = 1, alpha20 = 0, beta = 0",
                sets={"eps1": 1.0, "eps2": 1.0, "alpha20": 0.0, "beta": 0.0},
            ),
            Stage(
                "s2",
                "5.3.2 (2)",
                "increase alpha1 and k_s0 from (near) zero to an acceptable tracking",
                moves={"alpha1": _around(20.0, 3000.0), "ks0": _around(0.01, 20.0)},
                share=0.2,
                start={"alpha1": 20.0, "ks0": 0.01},
            ),
            Stage(
                "s3",
                "5.3.2 (3)",
                "increase alpha20, trade-off between alpha1, k_s0 and alpha20",
                moves={
                    "alpha20": (0.5, 30.0, True),
                    "alpha1": _around(20.0, 3000.0),
                    "ks0": _around(0.01, 20.0),
                },
                share=0.2,
                start={"alpha20": 0.66},
            ),
            Stage("s4", "5.3.2 (4)", "delta1, delta2 = halves of (e2)max, (int e2)max", derive="deltas"),
            Stage(
                "s5",
                "5.3.2 (5)",
                "eps1 down in [0.5, 1], eps2 up in [1, 1.5], compromise with k_s0 and alpha20",
                moves=dict(step5),
                share=0.2,
            ),
            Stage("s6a", "5.3.2 (6)->(4)", "repeat step 4 on the new best", derive="deltas"),
            Stage(
                "s6b",
                "5.3.2 (6)->(5)",
                "repeat step 5",
                moves=dict(step5),
                share=0.2,
            ),
            Stage(
                "s7",
                "5.3.2 (7)",
                "increase beta for a better index",
                moves={"beta": (0.0, 30.0, False)},
                share=0.2,
            ),
        ]
    raise TuneError(f"unknown controller {kind!r}; choose rise or tvf_rise")


def table2_gains(kind: str) -> dict[str, float]:
    from dataclasses import asdict

    from hil.control.laws import find_law

    return asdict(find_law(kind)[0].Gains())


# ---------------------------------------------------------------------------- one trial

_REF_CACHE: dict[Any, Any] = {}


def _setup(sc: Scenario):
    from hil.robot.model import DeltaParams
    from hil.robot.trajectory import PickAndPlace
    from hil.science import sim

    key = json.dumps(sc.as_dict(), sort_keys=True)
    hit = _REF_CACHE.get(key)
    if hit is None:
        params = DeltaParams(
            payload_kg=sc.payload_kg, forearm_elbow_share=sc.forearm_elbow_share, **sc.params
        )
        traj = PickAndPlace(params, sc.accel_g, z_m=sc.z_m, dwell_s=sc.dwell_s, cycles=sc.cycles)
        ref, states = sim.hold_then(traj.tabulate(sc.dt_s), sc.hold_s)
        hit = (params, ref, states)
        _REF_CACHE[key] = hit
    return hit


def evaluate(kind: str, gains: dict[str, float], sc: Scenario) -> dict[str, Any]:
    """One closed-loop run on the direct loop; its indices (over the tracking cycles)."""
    from hil.control.laws import make_law
    from hil.data import metrics
    from hil.data.record import RUN_STATE_TRACK
    from hil.robot.plant import PlantOptions
    from hil.science import sim

    params, ref, states = _setup(sc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the procedure passes through alpha2 = 0 on purpose
        ctl = make_law(kind, gains, params=params)
    po = PlantOptions(period_s=sc.dt_s, seed=sc.seed, **sc.plant)
    try:
        so = sim.SimOptions(extra_delay_cycles=sc.extra_delay_cycles)
    except sim.SimInputError as exc:
        raise TuneError(str(exc)) from exc
    q0 = None
    if sc.q0_offset_rad:
        q0 = np.asarray(ref.q_d[0]) + sc.q0_offset_rad
    try:
        rec = sim.simulate(params, ref, ctl, po, sim_options=so, run_state=states, q0=q0)
    except sim.SimError as exc:
        return {"failed": True, "reason": str(exc)}
    track = rec[rec["run_state"] == RUN_STATE_TRACK]
    return indices(track, params.torque_limit_nm, sc.dt_s, metrics, ctl.diagnostics)


def evaluate_many(kind: str, gains: dict[str, float], scs: tuple[Scenario, ...] | Scenario) -> dict[str, Any]:
    """`evaluate` on each scenario: the means of the indices (the maxima of e2 and int e2);
    failed if any run fails."""
    if isinstance(scs, Scenario):
        return evaluate(kind, gains, scs)
    runs = [evaluate(kind, gains, sc) for sc in scs]
    bad = [r for r in runs if r.get("failed")]
    if bad:
        return {"failed": True, "reason": bad[0].get("reason", "")}
    out: dict[str, Any] = {"failed": False}
    for k in ("rmse_x_mm", "energy_nm", "chatter_nm_s", "saturated_fraction"):
        out[k] = float(np.mean([r[k] for r in runs]))
    for k in ("e2_max", "int_e2_max"):
        if all(k in r for r in runs):
            out[k] = float(max(r[k] for r in runs))
    if len(runs) > 1:
        out["per_scenario_rmse_x_mm"] = [r["rmse_x_mm"] for r in runs]
    return out


def indices(
    track: np.ndarray, limit_nm: float, dt_s: float, metrics: Any = None, diagnostics: Any = ()
) -> dict[str, Any]:
    """RMSE_x, E_Gamma, chattering, saturation of tracking rows, and (e2)max, (∫e2)max where
    the law declares the diagnostics e2 and int_e2 (the RISE laws: section 5.3's thresholds)."""
    if metrics is None:
        from hil.data import metrics
    if track.shape[0] < 2 or not np.all(np.isfinite(track["e_x"])):
        return {"failed": True, "reason": "no finite tracking samples"}
    from hil.data.record import diag_field, diag_names

    tau = track["tau_applied_nm"]
    dur = track.shape[0] * dt_s
    out = {
        "failed": False,
        "rmse_x_mm": metrics.rmse_x_mm(track["e_x"]),
        "energy_nm": metrics.energy_nm(tau),
        "chatter_nm_s": float(np.abs(np.diff(tau, axis=0)).sum() / dur),
        "saturated_fraction": metrics.saturated_fraction(track["tau_cmd_nm"], limit_nm),
    }
    names = diag_names(diagnostics)
    for name in ("e2", "int_e2"):
        if name in names:
            out[f"{name}_max"] = float(np.abs(diag_field(track, diagnostics, name)).max())
    return out


def objective_value(res: dict[str, Any], chatter0: float) -> float:
    """J of the module docstring (OBJECTIVE_FORMULA)."""
    c = res["chatter_nm_s"] / chatter0 if chatter0 > 0 else 0.0
    return float(res["rmse_x_mm"] * (1.0 + W_CHATTER * c + W_SAT * res["saturated_fraction"]))


# ---------------------------------------------------------------------------- rig trials


def rig_evaluator(config_path: str, out_dir: Path, time_guard_s: float, margin_m: float = 0.03):
    """An evaluator running each trial as one `run_rig` of the config (lockstep CAN or
    realtime drives). Guards: the gains' search ranges (Stage.moves) bound every trial; the
    supervisor's limits apply as configured, with its workspace narrowed to the path's box
    plus `margin_m`; a cycle hook stops a trial past `time_guard_s` of wall time. A trial
    that does not end "completed" (supervisor stop, guard) is a failure. run_rig ends every
    run with the drives at rest: its end-of-run ramp to zero torque, then disable."""
    import dataclasses

    from hil.control.laws import make_law
    from hil.data import runlog
    from hil.data.record import RUN_STATE_TRACK
    from hil.rig import rigconfig
    from hil.rig.runner import reference_for, run_rig

    cfg = rigconfig.load(config_path)
    ref = reference_for(cfg)
    x = np.asarray(ref.x_d)
    s = cfg.safety
    safety = dataclasses.replace(
        s,
        workspace_radius_m=min(s.workspace_radius_m, float(np.hypot(x[:, 0], x[:, 1]).max()) + margin_m),
        workspace_z_min_m=max(s.workspace_z_min_m, float(x[:, 2].min()) - margin_m),
        workspace_z_max_m=min(s.workspace_z_max_m, float(x[:, 2].max()) + margin_m),
    )
    runs = out_dir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    counter = [0]

    def ev(kind: str, gains: dict[str, float], sc: Scenario) -> dict[str, Any]:
        counter[0] += 1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ctl = make_law(kind, gains, params=cfg.robot)
        c = cfg.replace(safety=safety, telemetry=dataclasses.replace(cfg.telemetry, enabled=False))
        t0 = time.monotonic()

        def guard(k: int) -> None:
            if time.monotonic() - t0 > time_guard_s:
                raise TimeoutError(f"trial time guard: {time_guard_s} s of wall time exceeded")

        run_id = f"trial-{os.getpid()}-{counter[0]}"
        try:
            out = run_rig(
                c,
                out_dir=runs,
                run_id=run_id,
                log=lambda _m: None,
                install_signals=False,
                controller=ctl,
                cycle_hook=guard,
            )
        except Exception as exc:  # RigError: nothing moved; any other: the run ended on it
            return {"failed": True, "reason": f"{type(exc).__name__}: {exc}"}
        if out.result.end_reason != "completed":
            return {"failed": True, "reason": f"supervisor: {out.result.end_reason}"}
        rows, meta = runlog.read_run(out.record_path)
        # at rest before the next trial: run_rig ends with the torque ramped to zero and the
        # drives disabled; if the arms still move in the last cycle, let them settle
        end_qd = float(np.abs(rows["qd"][-1]).max()) if rows.shape[0] else 0.0
        if end_qd > REST_QD_RAD_S:
            time.sleep(SETTLE_S)
        track = rows[rows["run_state"] == RUN_STATE_TRACK]
        res = indices(track, cfg.robot.torque_limit_nm, cfg.loop.period_s, None, runlog.diagnostics_of(meta))
        res["end_qd_max_rad_s"] = end_qd
        return res

    return ev, {
        "accel_g": cfg.trajectory.accel_g,
        "payload_kg": cfg.robot.payload_kg,
        "z_m": cfg.trajectory.z_m,
    }


# ---------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class TuneOptions:
    controller: str
    scenario: str = "payload_high_speed"
    trials: int = 200
    storage: str | None = None  # None: sqlite:///<out>/study.db
    sampler_seed: int = 0
    patience: int | None = None  # None: max(8, a third of the stage's budget)
    config: str | None = None
    time_guard_s: float = 60.0
    scenarios: tuple[Scenario, ...] | None = None  # explicit scenarios (then `scenario` names them)

    def __post_init__(self) -> None:
        stages_for(self.controller)
        if self.config is None and self.scenarios is None:
            scenarios_for(self.scenario)

        if (
            isinstance(self.trials, bool)
            or not isinstance(self.trials, int)
            or not 1 <= self.trials <= 100000
        ):
            raise TuneError(f"trials = {self.trials!r}: an integer in [1, 100000]")
        n_search = sum(1 for s in stages_for(self.controller) if s.moves)
        if self.trials < n_search:
            raise TuneError(
                f"trials = {self.trials}: {self.controller} has {n_search} searching stages, "
                "one trial each at least"
            )
        if self.patience is not None and (not isinstance(self.patience, int) or self.patience < 1):
            raise TuneError(f"patience = {self.patience!r}: an integer >= 1")

    def scenario_list(self) -> tuple[Scenario, ...]:
        return self.scenarios if self.scenarios is not None else scenarios_for(self.scenario)


def storage_url(opts: TuneOptions, out_dir: Path) -> str:
    return opts.storage or f"sqlite:///{(out_dir / 'study.db').resolve()}"


def open_storage(url: str):
    """An Optuna storage from a URL: an RDB URL (sqlite, postgresql, ...), or a journal file
    as `journal:///path/file.log` (JournalStorage + JournalFileBackend)."""

    if url.startswith("journal://"):
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        return JournalStorage(JournalFileBackend(url[len("journal://") :]))
    if url.startswith("sqlite:///"):
        import sqlite3

        path = url[len("sqlite:///") :]

        def connect() -> sqlite3.Connection:
            # Several processes on one file: wait for the lock instead of failing; WAL with
            # synchronous=NORMAL commits without an fsync each (a commit is ~12 ms on this
            # disk otherwise, 10 per trial): a crash of the process loses nothing, only a
            # power loss may lose the last trials, which a resumed study simply runs again.
            con = sqlite3.connect(path, timeout=60.0, check_same_thread=False)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=NORMAL")
            return con

        # Creating the schema is several statements, not one transaction: two processes on a
        # fresh file both insert alembic's version row and one fails. A lock file beside the
        # database serialises the opening (any process on this host, not only our workers).
        import fcntl

        with open(f"{path}.open-lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                return _rdb(url, {"creator": connect})
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    return _rdb(url, None)


def _rdb(url: str, engine_kwargs: dict[str, Any] | None):
    """RDBStorage, retried: processes opening a fresh database at once race to create its
    tables (one gets 'already exists' / a unique violation); the next attempt finds them."""
    import optuna
    import sqlalchemy.exc

    for attempt in range(6):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.OperationalError) as exc:
            racing = ("already exists", "duplicate key", "UNIQUE constraint", "locked")
            if attempt == 5 or not any(m in str(exc) for m in racing):
                raise TuneError(f"cannot open the storage {url!r}: {exc}") from exc
            time.sleep(0.2 * (attempt + 1))
        except Exception as exc:
            raise TuneError(f"cannot open the storage {url!r}: {exc}") from exc
    raise AssertionError("unreachable")


def _study_name(opts: TuneOptions, stage: Stage) -> str:
    return f"{opts.controller}:{opts.scenario}:{stage.name}"


def _stage_budget(opts: TuneOptions, stages: list[Stage]) -> dict[str, int]:
    """Trials per searching stage: shares of the budget, summing exactly to `trials`."""
    search = [s for s in stages if s.moves]
    raw = [opts.trials * s.share / sum(x.share for x in search) for s in search]
    n = [max(1, math.floor(r)) for r in raw]
    i = 0
    while sum(n) < opts.trials:
        n[i % len(n)] += 1
        i += 1
    while sum(n) > opts.trials and max(n) > 1:
        n[n.index(max(n))] -= 1
    return {s.name: k for s, k in zip(search, n, strict=True)}


def _finished(trials) -> list:
    import optuna

    return [t for t in trials if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)]


def _stage_done(study, budget: int, patience: int) -> tuple[bool, str]:
    import optuna

    all_t = study.get_trials(deepcopy=False)
    started = [t for t in all_t if t.state != optuna.trial.TrialState.WAITING]
    if len(started) >= budget:
        return True, "budget"
    done = sorted(_finished(all_t), key=lambda t: t.number)
    best, since = math.inf, 0
    for t in done:
        if t.state == optuna.trial.TrialState.COMPLETE and t.value < best - 1e-12:
            best, since = t.value, 0
        else:
            since += 1
    if since >= patience and any(t.state == optuna.trial.TrialState.COMPLETE for t in done):
        return True, f"no improvement for {patience} trials"
    return False, ""


def _best(study) -> Any | None:
    import optuna

    ok = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    return min(ok, key=lambda t: (t.value, t.number)) if ok else None


def _wait_idle(study, timeout_s: float) -> None:
    """Wait until no trial of `study` runs (another worker finishing the stage), at most
    `timeout_s` (a RUNNING trial of a killed process would never finish)."""
    import optuna

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not any(t.state == optuna.trial.TrialState.RUNNING for t in study.get_trials(deepcopy=False)):
            return
        time.sleep(0.05)


def _ranges(stage: Stage, gains: dict[str, float], tuned: set[str]) -> dict[str, list]:
    """The stage's search ranges: a gain that an earlier stage tuned is "modified again"
    (5.3.1 (3), 5.3.2 (3) and (5)) within a factor REFINE of its best, inside its range."""
    out = {}
    for k, (lo, hi, log) in stage.moves.items():
        if k in tuned and log and gains[k] > 0:
            lo, hi = max(lo, gains[k] / REFINE), min(hi, gains[k] * REFINE)
        out[k] = [lo, hi, log]
    return out


def _wait_attr(study, key: str, timeout_s: float = 30.0) -> bool:
    """Another worker creates a stage's ranges: wait until they are in the storage (False
    after `timeout_s`: its creator is gone)."""
    t_end = time.monotonic() + timeout_s
    while key not in study.user_attrs:
        if time.monotonic() > t_end:
            return False
        time.sleep(0.05)
    return True


def _start_stage(study, stage, gains, tuned, opts, ev, sc, chatter0, worker) -> tuple[list[str], dict]:
    """Set a stage's ranges and fixed values, and evaluate its start point (the previous
    stage's best, or the stage's own start values) as its first trial."""
    import optuna

    moves = _ranges(stage, gains, tuned)
    x0 = {k: _clip(stage.start.get(k, gains[k]), lo, hi) for k, (lo, hi, _) in moves.items()}
    fixed = {k: v for k, v in gains.items() if k not in stage.moves}
    study.set_user_attr("moves", moves)
    g = {**fixed, **x0}
    t0 = time.perf_counter()
    res = ev(opts.controller, g, sc)
    r = {
        **res,
        "gains": g,
        "worker": worker,
        "pid": os.getpid(),
        "wall_s": time.perf_counter() - t0,
        "start": True,
    }
    dists = {k: optuna.distributions.FloatDistribution(lo, hi, log=log) for k, (lo, hi, log) in moves.items()}
    failed = bool(res.get("failed"))
    value = None if failed else objective_value(res, chatter0)
    study.add_trial(
        optuna.trial.create_trial(
            params=x0,
            distributions=dists,
            value=value,
            state=optuna.trial.TrialState.FAIL if failed else optuna.trial.TrialState.COMPLETE,
            user_attrs={"r": r},
        )
    )
    study.set_user_attr("fixed", fixed)  # last: the others wait for it
    mine = [t.number for t in study.get_trials(deepcopy=False) if t.user_attrs.get("r", {}).get("start")]
    return [f"{stage.name}#{n}" for n in mine[-1:]], {
        "number": mine[-1] if mine else None,
        "value": value,
        **res,
    }


def _sampler(stage: Stage, seed: int):
    import optuna

    if len(stage.moves) >= 3:
        # started from the previous best, evaluated first (CMA-ES's x0 is deprecated since Optuna 4.9)
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=min(5, max(2, len(stage.moves) * 2)))


def _clip(v: float, lo: float, hi: float) -> float:
    return float(min(max(v, lo), hi))


def run_worker(
    opts: TuneOptions,
    out_dir: str | Path,
    *,
    worker: int = 0,
    evaluator: Callable[[str, dict[str, float], Scenario], dict[str, Any]] | None = None,
    on_trial: Callable[[dict[str, Any]], None] | None = None,
) -> list[int]:
    """Walk the stages, taking part in each stage's study until its stopping rule holds.
    Returns the (stage study, trial number) list this worker evaluated, as 'stage#number'."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    storage = open_storage(storage_url(opts, out))
    stages = stages_for(opts.controller)
    budget = _stage_budget(opts, stages)
    ev = evaluator or evaluate_many
    sc = opts.scenario_list() if opts.config is None else ()
    chatter0 = _baseline(opts, storage, ev, sc)["chatter_nm_s"]
    gains = table2_gains(opts.controller)
    mine: list[str] = []
    tuned: set[str] = set()  # gains moved by an earlier stage
    for stage in stages:
        gains.update(stage.sets)
        name = _study_name(opts, stage)
        if stage.derive or not stage.moves:
            study = optuna.create_study(
                study_name=name, storage=storage, direction="minimize", load_if_exists=True
            )
        else:
            # The worker that creates a stage's study (creation is atomic in every storage: a
            # unique name) sets its ranges and fixed values and evaluates its start point.
            # No enqueued (WAITING) trial: two workers can pop the same one on SQLite.
            try:
                study = optuna.create_study(study_name=name, storage=storage, direction="minimize")
                claimed = True
            except optuna.exceptions.DuplicatedStudyError:
                study = optuna.load_study(study_name=name, storage=storage)
                claimed = not _wait_attr(study, "fixed")  # its creator died before: take over
        if stage.derive == "deltas":
            gains.update(_derive_deltas(study, gains, opts, stage, ev, sc, chatter0))
            continue
        if not stage.moves:
            continue
        if claimed:
            started, info = _start_stage(study, stage, gains, tuned, opts, ev, sc, chatter0, worker)
            mine += started
            if on_trial:
                on_trial({"stage": stage.name, **info})
        moves = {k: tuple(v) for k, v in study.user_attrs["moves"].items()}
        fixed = dict(study.user_attrs["fixed"])
        study.sampler = _sampler(stage, opts.sampler_seed + 1000 * worker + len(study.trials))
        patience = opts.patience or max(8, budget[stage.name] // 3)
        while True:
            done, _why = _stage_done(study, budget[stage.name], patience)
            if done:
                break
            trial = study.ask()
            g = dict(fixed)
            for k, (lo, hi, log) in moves.items():
                g[k] = trial.suggest_float(k, lo, hi, log=log)
            t0 = time.perf_counter()
            res = ev(opts.controller, g, sc)
            wall = time.perf_counter() - t0
            # one user attribute (one storage write) for all of the trial's results
            trial.set_user_attr(
                "r", {**res, "gains": g, "worker": worker, "pid": os.getpid(), "wall_s": wall}
            )
            if res.get("failed"):
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                value = None
            else:
                value = objective_value(res, chatter0)
                study.tell(trial, value)
            mine.append(f"{stage.name}#{trial.number}")
            if on_trial:
                on_trial({"stage": stage.name, "number": trial.number, "value": value, **res})
        _wait_idle(study, 2 * opts.time_guard_s)
        tuned.update(stage.moves)
        b = _best(study)
        if b is not None:
            gains.update(b.user_attrs["r"]["gains"])
    return mine


def _baseline(opts: TuneOptions, storage, ev, sc: Scenario) -> dict[str, Any]:
    """Table 2's gains on the scenario, computed once and kept in the storage."""
    import optuna

    study = optuna.create_study(
        study_name=f"{opts.controller}:{opts.scenario}:baseline", storage=storage, load_if_exists=True
    )
    got = study.user_attrs.get("baseline")
    if got is None:
        g = table2_gains(opts.controller)
        res = ev(opts.controller, g, sc)
        if res.get("failed"):
            raise TuneError(f"Table 2's {opts.controller} fails on scenario {opts.scenario}: {res['reason']}")
        got = {"gains": g, **res}
        study.set_user_attr("baseline", got)
    return got


def _derive_deltas(study, gains, opts, stage, ev, sc, chatter0) -> dict[str, float]:
    """TVF-RISE step 4: delta1, delta2 from the best trial so far (kept in the stage's study,
    so every worker derives the same values)."""
    got = study.user_attrs.get("deltas")
    if got is None:
        res = ev(opts.controller, gains, sc)
        if res.get("failed"):
            raise TuneError(f"step 4: the best gains so far fail: {res['reason']}")
        got = {"delta1": max(0.5 * res["e2_max"], 1e-6), "delta2": max(0.5 * res["int_e2_max"], 1e-6)}
        study.set_user_attr("deltas", got)
        study.set_user_attr("measured", {"e2_max": res["e2_max"], "int_e2_max": res["int_e2_max"]})
    return dict(got)


# ---------------------------------------------------------------------------- the whole


def _worker_proc(opts: TuneOptions, out_dir: str, worker: int, q) -> None:
    try:
        mine = run_worker(opts, out_dir, worker=worker, evaluator=_proc_evaluator(opts, out_dir))
        q.put(("ok", worker, mine))
    except Exception as exc:  # reported to the parent, which raises
        q.put(("error", worker, f"{type(exc).__name__}: {exc}"))


def _proc_evaluator(opts: TuneOptions, out_dir: str):
    if opts.config is None:
        return None
    return rig_evaluator(opts.config, Path(out_dir), opts.time_guard_s)[0]


def tune(
    opts: TuneOptions, out_dir: str | Path, *, workers: int = 1, progress: bool = True, figures: bool = True
) -> dict[str, Any]:
    """Run (or continue) the staged study with `workers` processes, then write tune.json,
    gains.toml and the plots into `out_dir`. Returns the tune.json document."""
    import multiprocessing as mp

    from hil.science import sim

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not isinstance(workers, int) or not 1 <= workers <= 64:
        raise TuneError(f"workers = {workers!r}: an integer in [1, 64]")
    if opts.config is not None and workers > 1:
        raise TuneError("a rig is one robot: --config runs its trials one at a time (--workers 1)")
    sim.warmup()
    url = storage_url(opts, out)
    open_storage(url)  # fail early on a bad URL
    ev = _proc_evaluator(opts, str(out))  # and on a bad rig config
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.trials, desc=f"tune {opts.controller}", unit="trial")
    t0 = time.perf_counter()
    if workers == 1:
        best = [math.inf]

        def tick(info: dict[str, Any]) -> None:
            if bar is not None:
                if info.get("rmse_x_mm") is not None and not info.get("failed"):
                    best[0] = min(best[0], info["rmse_x_mm"])
                bar.set_postfix_str(f"best RMSE_x {best[0]:.4f} mm")
                bar.update(1)

        run_worker(opts, out, worker=0, evaluator=ev, on_trial=tick)
    else:
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        q = ctx.Queue()
        procs = [ctx.Process(target=_worker_proc, args=(opts, str(out), w, q)) for w in range(workers)]
        for p in procs:
            p.start()
        errors, left = [], workers
        while left:
            try:
                status, w, payload = q.get(timeout=0.5)
                left -= 1
                if status == "error":
                    errors.append(f"worker {w}: {payload}")
            except Exception:
                if not any(p.is_alive() for p in procs) and q.empty():
                    break
            if bar is not None:
                n, bx = _count_and_best(opts, url)
                bar.n = n
                bar.set_postfix_str(f"best RMSE_x {bx:.4f} mm")
                bar.refresh()
        for p in procs:
            p.join()
        if errors:
            raise TuneError("; ".join(errors))
    if bar is not None:
        bar.close()
    doc = summarize(opts, out)
    doc["wall_time_s"] = time.perf_counter() - t0
    doc["workers"] = workers
    write_outputs(doc, out, figures=figures)
    return doc


def _count_and_best(opts: TuneOptions, url: str) -> tuple[int, float]:
    import optuna

    storage = open_storage(url)
    n, best = 0, math.inf
    for s in stages_for(opts.controller):
        if not s.moves:
            continue
        try:
            st = optuna.load_study(study_name=_study_name(opts, s), storage=storage)
        except KeyError:
            continue
        for t in st.get_trials(deepcopy=False):
            if t.state == optuna.trial.TrialState.COMPLETE:
                n += 1
                best = min(best, t.user_attrs.get("r", {}).get("rmse_x_mm", math.inf))
            elif t.state == optuna.trial.TrialState.FAIL:
                n += 1
    return n, best


def summarize(opts: TuneOptions, out_dir: str | Path) -> dict[str, Any]:
    """The tune.json document from the storage."""
    import optuna

    out = Path(out_dir)
    url = storage_url(opts, out)
    storage = open_storage(url)
    base = optuna.load_study(study_name=f"{opts.controller}:{opts.scenario}:baseline", storage=storage)
    b0 = base.user_attrs["baseline"]
    stages_doc, history, overall = [], [], None
    budget = _stage_budget(opts, stages_for(opts.controller))
    for s in stages_for(opts.controller):
        entry: dict[str, Any] = {"name": s.name, "step": s.step, "text": s.text, "sets": s.sets}
        try:
            st = optuna.load_study(study_name=_study_name(opts, s), storage=storage)
        except KeyError:
            stages_doc.append({**entry, "status": "not started"})
            continue
        if s.derive:
            entry.update(st.user_attrs.get("measured", {}), derived=st.user_attrs.get("deltas"))
            stages_doc.append(entry)
            continue
        if not s.moves:
            stages_doc.append(entry)
            continue
        trials = sorted(_finished(st.get_trials(deepcopy=False)), key=lambda t: t.number)
        b = _best(st)
        patience = opts.patience or max(8, budget[s.name] // 3)
        done, why = _stage_done(st, budget[s.name], patience)
        entry.update(
            moves=st.user_attrs.get("moves"),
            sampler="CMA-ES" if len(s.moves) >= 3 else "TPE",
            budget=budget[s.name],
            patience=patience,
            trials=len(trials),
            failed=sum(t.state == optuna.trial.TrialState.FAIL for t in trials),
            stopped_by=why if done else "running",
            start=st.user_attrs.get("fixed"),
            best=None
            if b is None
            else {
                "objective": b.value,
                "gains": b.user_attrs["r"]["gains"],
                "rmse_x_mm": b.user_attrs["r"]["rmse_x_mm"],
            },
        )
        try:
            if (
                len([t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]) >= 4
                and len(s.moves) > 1
            ):
                entry["importance"] = optuna.importance.get_param_importances(st)
        except Exception as exc:  # importance needs enough distinct trials
            entry["importance_error"] = str(exc)
        stages_doc.append(entry)
        for t in trials:
            history.append(
                {
                    "stage": s.name,
                    "number": t.number,
                    "value": t.value if t.state == optuna.trial.TrialState.COMPLETE else None,
                    "rmse_x_mm": t.user_attrs.get("r", {}).get("rmse_x_mm"),
                    "gains": t.user_attrs.get("r", {}).get("gains"),
                    "worker": t.user_attrs.get("r", {}).get("worker"),
                    "reason": t.user_attrs.get("r", {}).get("reason"),
                }
            )
        if b is not None and (overall is None or b.value <= overall.value):  # a tie: the later stage
            overall = b
    best = None
    if overall is not None:
        u = overall.user_attrs["r"]
        best = {
            "gains": u["gains"],
            "objective": overall.value,
            "rmse_x_mm": u["rmse_x_mm"],
            "energy_nm": u["energy_nm"],
            "saturated_fraction": u["saturated_fraction"],
            "chatter_nm_s": u["chatter_nm_s"],
            "per_scenario_rmse_x_mm": u.get("per_scenario_rmse_x_mm"),
        }
    return {
        "controller": opts.controller,
        "scenario": opts.scenario if opts.config is None else f"config:{opts.config}",
        "scenario_def": None if opts.config else [x.as_dict() for x in opts.scenario_list()],
        "trials": len(history),
        "budget_trials": opts.trials,
        "storage": url,
        "objective": OBJECTIVE_FORMULA,
        "baseline": {
            "gains": b0["gains"],
            "rmse_x_mm": b0["rmse_x_mm"],
            "energy_nm": b0["energy_nm"],
            "saturated_fraction": b0["saturated_fraction"],
            "chatter_nm_s": b0["chatter_nm_s"],
            "objective": objective_value(b0, b0["chatter_nm_s"]),
        },
        "best": best,
        "stages": stages_doc,
        "history": history,
    }


def gains_toml(kind: str, gains: dict[str, float]) -> str:
    lines = [f"# tuned by hil tune ({kind}); paste into a rig config", "[controller]", f'kind = "{kind}"', ""]
    lines.append("[controller.gains]")
    for k, v in gains.items():
        lines.append(f"{k} = {float(v)!r}")
    return "\n".join(lines) + "\n"


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_outputs(doc: dict[str, Any], out_dir: Path, figures: bool = True) -> None:
    _atomic_write(out_dir / "tune.json", json.dumps(doc, indent=1, default=float))
    if doc["best"] is not None:
        _atomic_write(out_dir / "gains.toml", gains_toml(doc["controller"], doc["best"]["gains"]))
    if figures:
        plot(doc, out_dir)


def plot(doc: dict[str, Any], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    hist = doc["history"]
    names = [s["name"] for s in doc["stages"]]
    # history: the objective per trial, best so far, stages coloured
    fig, ax = plt.subplots(figsize=(8, 4))
    best, xs, bs = math.inf, [], []
    for i, h in enumerate(hist):
        if h["value"] is not None:
            ax.scatter(i, h["value"], s=8, color=f"C{names.index(h['stage']) % 10}")
            best = min(best, h["value"])
        xs.append(i)
        bs.append(best)
    ax.plot(xs, bs, "k-", lw=1, label="best so far")
    ax.axhline(doc["baseline"]["objective"], color="r", ls="--", label="Table 2")
    ax.set_yscale("log")
    ax.set(xlabel="trial (stage order)", ylabel="objective J", title=f"{doc['controller']}: history")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "history.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    # stages: best RMSE per stage
    st = [s for s in doc["stages"] if s.get("best")]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar([s["step"] for s in st], [s["best"]["rmse_x_mm"] for s in st])
    ax.axhline(doc["baseline"]["rmse_x_mm"], color="r", ls="--", label="Table 2")
    ax.set(ylabel="best RMSE_x [mm]", title="stages")
    ax.tick_params(axis="x", rotation=30)
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "stages.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    # importance per stage
    imp = [s for s in doc["stages"] if s.get("importance")]
    fig, axs = plt.subplots(1, max(1, len(imp)), figsize=(3 * max(1, len(imp)), 3), squeeze=False)
    for ax, s in zip(axs[0], imp, strict=False):
        ax.barh(list(s["importance"]), list(s["importance"].values()))
        ax.set_title(s["step"], fontsize=8)
    fig.suptitle("parameter importance (optuna.importance, fANOVA)")
    fig.tight_layout()
    paths.append(out_dir / "importance.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    # gains' evolution: the best-so-far gains along the trials
    keys = list(doc["baseline"]["gains"])
    fig, axs = plt.subplots(len(keys), 1, figsize=(7, 1.3 * len(keys)), sharex=True)
    cur, best = None, math.inf
    series = {k: [] for k in keys}
    for h in hist:
        if h["value"] is not None and h["value"] < best:
            best, cur = h["value"], h["gains"]
        for k in keys:
            series[k].append(np.nan if cur is None else cur.get(k, np.nan))
    for ax, k in zip(np.atleast_1d(axs), keys, strict=True):
        ax.plot(series[k])
        ax.axhline(doc["baseline"]["gains"][k], color="r", ls="--", lw=0.8)
        ax.set_ylabel(k, fontsize=8)
    np.atleast_1d(axs)[-1].set_xlabel("trial (stage order)")
    fig.suptitle("gains of the best trial so far (red: Table 2)")
    fig.tight_layout()
    paths.append(out_dir / "gains_evolution.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths
