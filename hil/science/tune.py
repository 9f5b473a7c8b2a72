"""Automatic tuning of any law whose gains declare ranges (`hil tune --controller SPEC`).

A law's procedure is its own declaration (`Law.tuning`, a tuple of
`hil.control.laws.api.TuningStage`): RISE and TVF-RISE declare the steps of sections 5.3.1 and
5.3.2; a law that declares none gets a search over its tunable gains (`GainSpec.search_range`,
log or linear as declared): TPE over the declared ranges, then CMA-ES near the best. Each
stage has the gains it fixes (`sets`), the gains it moves (with their search ranges), where it
starts (the previous stage's best, evaluated as the first trial) and its stopping rule (a share
of the trial budget, and no improvement for `patience` trials). A stage's search is an Optuna
study (TPE for one or two new gains, CMA-ES for more or for a refinement; a gain that an
earlier stage tuned is searched within a factor REFINE of its best, so CMA-ES's initial mean,
the centre of the log range, is that best), one study per stage in the same storage, so the
whole procedure is resumable.

Reproducible: one driver (`run_study`) asks each stage's trials in fixed batches
(`TuneOptions.batch`), the sampler seeded from the tune's seed, the stage and the number of
trials told; a pool of any size evaluates a batch and the driver tells the results in trial
order; every stopping rule counts trials, none reads a clock. The same options give the same
trials and the same best with 1 or N workers, loaded machine or idle. (`run_worker` is the
other mode: independent processes, on other machines too, sharing one `--storage`: every trial
stored once and the budgets kept, but which trials run depends on timing.)

Objective (the same in every stage, so stages compare; "weighed as steps 4 and 7 weigh them":
tracking first, then a smoother input and no saturation):

    J = RMSE_x [mm] * (1 + W_CHATTER * C / C_0 + W_SAT * s)

with C = total variation of the applied torque per second of tracking, sum over the three
joints of |tau_k - tau_k-1| / T [N m/s], C_0 the same for the law's default gains (Table 2's
for the paper's laws) on the same scenario (so the chattering term is 1 W_CHATTER at that
level), and s the fraction of tracking cycles where a motor saturates. A trial whose run fails
(the plant leaves its range, a supervisor stop on a rig, a guard) is told to Optuna as FAIL.

A computed step (`TuningStage.measure`, TVF-RISE's step 4) sets gains to a fraction of the
measured max of a diagnostic on the best gains so far (delta1, delta2 = halves of (e2)max and
(∫e2)max); TVF-RISE's step 6 repeats steps 4 and 5 once.
"""

from __future__ import annotations

import dataclasses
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

from hil.control.laws.api import TuningStage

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
FINAL_SEED_BASE = 1_000_000  # the final polish of tune s: seed FINAL_SEED_BASE + s (no restart's)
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


# A stage is the law's own declaration (`Law.tuning`, hil.control.laws.api.TuningStage):
# the paper's laws declare their section 5.3 steps there; tune.py knows no law by name.
Stage = TuningStage

GENERIC_EXPLORE_SHARE = 0.5  # a law without its own procedure: TPE over the declared ranges,
# then CMA-ES (with two gains or more) within REFINE of the best for the rest of the budget


def _law(spec: str):
    from hil.control.laws import LawError, find_law

    try:
        return find_law(spec)[0]
    except (LookupError, LawError) as exc:  # PluginError is a LookupError
        raise TuneError(f"unknown controller {spec!r}: {exc}") from exc


def generic_stages(law: Any) -> list[Stage]:
    """The search of a law that declares no procedure of its own: its tunable gains
    (`GainSpec.search_range`, log or linear as declared), explored by TPE, then refined by
    CMA-ES near the best (one stage only for a single gain)."""
    from hil.control.laws import gain_specs

    moves = {
        g.name: (g.search_range[0], g.search_range[1], g.scale == "log")
        for g in gain_specs(law.Gains)
        if g.tunable
    }
    if not moves:
        raise TuneError(
            f"controller {law.name!r} declares no tunable gain (a gain(...) field with a finite range,"
            " lo > 0 on a log scale, or search=(lo, hi))"
        )
    explore = Stage(
        "explore",
        "search (1)",
        "TPE over the declared ranges of every tunable gain, from the defaults",
        moves=dict(moves),
        share=GENERIC_EXPLORE_SHARE if len(moves) > 1 else 1.0,
        sampler="tpe",
    )
    if len(moves) == 1:
        return [explore]
    refine = Stage(
        "refine",
        "search (2)",
        f"CMA-ES within a factor {REFINE} of the best (log gains) over every tunable gain",
        moves=dict(moves),
        share=1.0 - GENERIC_EXPLORE_SHARE,
        sampler="cmaes",
    )
    return [explore, refine]


def stages_for(kind: str) -> list[Stage]:
    """The stages of a law: its own declared procedure (`Law.tuning`: the paper's laws declare
    sections 5.3.1 / 5.3.2), else the generic search over its declared gain ranges."""
    law = _law(kind)
    if law.tuning:
        return list(law.tuning)
    return generic_stages(law)


def polish_stage(stages: list[Stage], share: float) -> Stage:
    """A last stage after a law's procedure (TuneOptions.polish > 0): CMA-ES over every gain
    any earlier stage searched (each in the interval of the last stage that moved it, log
    gains within REFINE of their best), started at the best so far. `share`: of the budget."""
    moves: dict[str, tuple[float, float, bool]] = {}
    for st in stages:
        moves.update(st.moves)
    total = sum(st.share for st in stages if st.moves)
    return Stage(
        "polish",
        "polish",
        "CMA-ES over every searched gain at once, from the best so far",
        moves=moves,
        share=total * share / (1.0 - share),
        sampler="cmaes",
    )


def table2_gains(kind: str) -> dict[str, float]:
    """The law's default gains (Table 2's for the paper's laws): the baseline of a tune."""
    from dataclasses import asdict

    return asdict(_law(kind).Gains())


default_gains = table2_gains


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
    """`evaluate` on each scenario: the means of the indices (the maxima of the `_max` ones);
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
    for k in runs[0]:
        if k.endswith("_max") and all(k in r for r in runs):
            out[k] = float(max(r[k] for r in runs))
    if len(runs) > 1:
        out["per_scenario_rmse_x_mm"] = [r["rmse_x_mm"] for r in runs]
    return out


def indices(
    track: np.ndarray, limit_nm: float, dt_s: float, metrics: Any = None, diagnostics: Any = ()
) -> dict[str, Any]:
    """`hil.data.metrics.tracking_indices` (`metrics`: kept for the callers that pass it)."""
    from hil.data.metrics import tracking_indices

    return tracking_indices(track, limit_nm, dt_s, diagnostics)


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
    # Trials as jobs of a live rig (hil.rig.serve_trials.ServeTarget): a running `hil serve`,
    # or a rig config started as one; the robot is brought up once, not per trial.
    serve: Any = None
    scenarios: tuple[Scenario, ...] | None = None  # explicit scenarios (then `scenario` names them)
    batch: int = 4  # asks per batch (fixed: the trials do not depend on the number of workers)
    polish: float = 0.0  # share of the budget for a last CMA-ES stage over every searched gain
    restarts: int = 1  # multi-start: the whole procedure this many times (`trials` each), best kept
    tag: str = ""  # appended to the study names (a restart's own studies in a shared storage)
    # Multi-start only: this many more trials of one CMA-ES over every searched gain, started at
    # the best restart's gains (log gains within REFINE of them): the restarts find the basin,
    # the final polish its bottom. 0: none.
    final_polish: int = 0
    # The gains the procedure starts from instead of the law's defaults (the final polish starts
    # from the best restart); a gain given here counts as tuned: a log gain is searched within
    # REFINE of it.
    start_gains: dict[str, float] | None = None
    polish_only: bool = False  # the polish stage alone (share 1: the final polish of a tune)
    # CMA-ES's initial step in the final polish (and any polish_only run), a share of each
    # searched gain's interval (Optuna's normalised space). Optuna's default, 1/6, samples a
    # REFINE box so widely that the median trial is ~2.5x the start's J: a search, no polish.
    final_sigma0: float = 0.05

    def __post_init__(self) -> None:
        if (
            isinstance(self.restarts, bool)
            or not isinstance(self.restarts, int)
            or not 1 <= self.restarts <= 50
        ):
            raise TuneError(f"restarts = {self.restarts!r}: an integer in [1, 50]")
        if not (isinstance(self.polish, int | float) and 0.0 <= self.polish < 0.9):
            raise TuneError(f"polish = {self.polish!r}: a share of the budget in [0, 0.9)")
        if (
            isinstance(self.final_polish, bool)
            or not isinstance(self.final_polish, int)
            or not 0 <= self.final_polish <= 100000
        ):
            raise TuneError(f"final_polish = {self.final_polish!r}: an integer in [0, 100000]")
        if self.final_polish and self.restarts < 2:
            raise TuneError("final_polish polishes the best of the restarts: it needs restarts >= 2")
        stages_for(self.controller)
        if not (isinstance(self.final_sigma0, int | float) and 0.0 < self.final_sigma0 <= 0.5):
            raise TuneError(f"final_sigma0 = {self.final_sigma0!r}: a share of the interval in (0, 0.5]")
        if self.start_gains is not None:
            known = table2_gains(self.controller)
            bad = sorted(set(self.start_gains) - set(known))
            if bad:
                raise TuneError(f"start_gains: {self.controller} has no gain {', '.join(bad)}")
            for k, v in self.start_gains.items():
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise TuneError(f"start_gains[{k!r}] = {v!r}: a finite number")
        if self.config is not None and self.serve is not None:
            raise TuneError("config (a run_rig per trial) or serve (jobs of a live rig): not both")
        if not self.on_rig and self.scenarios is None:
            scenarios_for(self.scenario)

        if (
            isinstance(self.trials, bool)
            or not isinstance(self.trials, int)
            or not 1 <= self.trials <= 100000
        ):
            raise TuneError(f"trials = {self.trials!r}: an integer in [1, 100000]")
        n_search = sum(1 for s in self.stages() if s.moves)
        if self.trials < n_search:
            raise TuneError(
                f"trials = {self.trials}: {self.controller} has {n_search} searching stages, "
                "one trial each at least"
            )
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or not 1 <= self.batch <= 256:
            raise TuneError(f"batch = {self.batch!r}: an integer in [1, 256]")
        if self.patience is not None and (not isinstance(self.patience, int) or self.patience < 1):
            raise TuneError(f"patience = {self.patience!r}: an integer >= 1")

    @property
    def on_rig(self) -> bool:
        """The trials run on a rig (one robot: one trial at a time), not on the direct loop."""
        return self.config is not None or self.serve is not None

    def stages(self) -> list[Stage]:
        """The law's stages (`stages_for`), and the polish stage when `polish` > 0; with
        `polish_only`, the polish stage alone (the whole budget)."""
        st = stages_for(self.controller)
        if self.polish_only:
            return [dataclasses.replace(polish_stage(st, 0.5), share=1.0)]
        return [*st, polish_stage(st, self.polish)] if self.polish > 0 else st

    def initial_gains(self) -> tuple[dict[str, float], set[str]]:
        """The gains the first stage starts from (the law's defaults, overridden by
        `start_gains`) and the set of gains that count as tuned already."""
        gains = table2_gains(self.controller)
        if self.start_gains is None:
            return gains, set()
        gains.update({k: float(v) for k, v in self.start_gains.items()})
        return gains, set(self.start_gains)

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
        except sqlalchemy.exc.DatabaseError as exc:  # PostgreSQL's DuplicateTable: ProgrammingError
            racing = ("already exists", "duplicate key", "UNIQUE constraint", "locked")
            if attempt == 5 or not any(m in str(exc) for m in racing):
                raise TuneError(f"cannot open the storage {url!r}: {exc}") from exc
            time.sleep(0.2 * (attempt + 1))
        except Exception as exc:
            raise TuneError(f"cannot open the storage {url!r}: {exc}") from exc
    raise AssertionError("unreachable")


def _study_name(opts: TuneOptions, stage: Stage) -> str:
    return f"{opts.controller}:{opts.scenario}{opts.tag}:{stage.name}"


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


def sampler_name(stage: Stage) -> str:
    """The Optuna sampler of a stage: its declared one, or TPE for one or two gains and
    CMA-ES for three or more ("auto")."""
    if stage.sampler != "auto":
        return "CMA-ES" if stage.sampler == "cmaes" and len(stage.moves) >= 2 else "TPE"
    return "CMA-ES" if len(stage.moves) >= 3 else "TPE"


def _sampler(stage: Stage, seed: int, x0: dict[str, float] | None = None, sigma0: float | None = None):
    """The stage's sampler (`sampler_name`); CMA-ES starts at `x0`, the stage's start point
    (evaluated as its first trial), with the initial step `sigma0` (None: Optuna's default)."""
    import optuna

    if sampler_name(stage) == "CMA-ES":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # x0, sigma0: deprecated since Optuna 4.9, kept until 6.0
            return optuna.samplers.CmaEsSampler(
                x0=x0, sigma0=sigma0, seed=seed, warn_independent_sampling=False
            )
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
    stages = opts.stages()
    budget = _stage_budget(opts, stages)
    ev = evaluator or evaluate_many
    sc = opts.scenario_list() if not opts.on_rig else ()
    chatter0 = _baseline(opts, storage, ev, sc)["chatter_nm_s"]
    gains, tuned = opts.initial_gains()  # tuned: gains moved by an earlier stage
    mine: list[str] = []
    for stage in stages:
        gains.update(stage.sets)
        name = _study_name(opts, stage)
        if stage.measure or not stage.moves:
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
        if stage.measure:
            gains.update(_measure_step(study, gains, opts, stage, ev, sc))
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
        study.sampler = _sampler(
            stage,
            opts.sampler_seed + 1000 * worker + len(study.trials),
            sigma0=opts.final_sigma0 if opts.polish_only else None,
        )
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
        study_name=f"{opts.controller}:{opts.scenario}{opts.tag}:baseline",
        storage=storage,
        load_if_exists=True,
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


def _measure_step(study, gains, opts, stage, ev, sc) -> dict[str, float]:
    """A computed step (`TuningStage.measure`, TVF-RISE step 4): each gain set to a fraction of
    the measured max of a diagnostic on the best gains so far (kept in the stage's study, so
    every worker and every resume derives the same values)."""
    got = study.user_attrs.get("derived")
    if got is None:
        res = ev(opts.controller, gains, sc)
        if res.get("failed"):
            raise TuneError(f"step {stage.step or stage.name}: the best gains so far fail: {res['reason']}")
        got, measured = {}, {}
        for m in stage.measure:
            key = f"{m.diagnostic}_max"
            if key not in res:
                raise TuneError(f"step {stage.name}: no measured {key} (the law writes no {m.diagnostic})")
            measured[key] = res[key]
            got[m.gain] = max(m.fraction * res[key], m.floor)
        study.set_user_attr("derived", got)
        study.set_user_attr("measured", measured)
    return dict(got)


# ---------------------------------------------------------------------------- the deterministic driver


def _batch_seed(seed: int, stage_index: int, n_told: int) -> int:
    """The sampler seed of one batch of asks: a function of the tune's seed, the stage and how
    many of its trials are told, nothing else (not the worker, not the clock)."""
    return int(np.random.SeedSequence([int(seed), stage_index, n_told]).generate_state(1)[0])


def _start_point(study) -> dict[str, float] | None:
    for t in study.get_trials(deepcopy=False):
        if t.user_attrs.get("r", {}).get("start"):
            return dict(t.params)
    return None


def _tell(study, trial: tuple, g: dict[str, float], res: dict[str, Any], chatter0: float, extra: dict):
    import optuna

    trial_number, trial_id, _ = trial
    # one user attribute (one storage write) for all of the trial's results
    study._storage.set_trial_user_attr(trial_id, "r", {**res, "gains": g, **extra})
    if res.get("failed"):
        study.tell(trial_number, state=optuna.trial.TrialState.FAIL)
        return None
    value = objective_value(res, chatter0)
    study.tell(trial_number, value)
    return value


def run_study(
    opts: TuneOptions,
    out_dir: str | Path,
    *,
    evaluate_batch: Callable[[list[tuple[str, dict[str, float], Any]]], list[dict[str, Any]]] | None = None,
    evaluator: Callable[[str, dict[str, float], Any], dict[str, Any]] | None = None,
    on_trial: Callable[[dict[str, Any]], None] | None = None,
) -> None:
    """Walk the stages as one driver: each searching stage asks `opts.batch` trials at a time
    (the sampler seeded from the tune's seed, the stage and the trials told so far), has them
    evaluated by `evaluate_batch` (in order: in this process, or a pool of any size), tells
    them in trial order, and stops on trial counts only (its budget, `patience` told trials
    without improvement, checked between batches). So the same options give the same trials,
    gains and results with any number of workers, on an idle or a loaded machine.

    Resumable: trials a killed driver left RUNNING are evaluated with their stored parameters
    first, so a resumed study tells what an uninterrupted one would have told."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    storage = open_storage(storage_url(opts, out))
    stages = opts.stages()
    budget = _stage_budget(opts, stages)
    ev = evaluator or evaluate_many
    if evaluate_batch is None:

        def evaluate_batch(items):
            return [ev(*it) for it in items]

    sc = opts.scenario_list() if not opts.on_rig else ()
    chatter0 = _baseline(opts, storage, ev, sc)["chatter_nm_s"]
    gains, tuned = opts.initial_gains()
    running = optuna.trial.TrialState.RUNNING
    for index, stage in enumerate(stages):
        gains.update(stage.sets)
        study = optuna.create_study(
            study_name=_study_name(opts, stage), storage=storage, direction="minimize", load_if_exists=True
        )
        if stage.measure:
            gains.update(_measure_step(study, gains, opts, stage, ev, sc))
            continue
        if not stage.moves:
            continue
        if "fixed" not in study.user_attrs:
            _, info = _start_stage(study, stage, gains, tuned, opts, ev, sc, chatter0, 0)
            if on_trial:
                on_trial({"stage": stage.name, **info})
        moves = {k: tuple(v) for k, v in study.user_attrs["moves"].items()}
        fixed = dict(study.user_attrs["fixed"])
        patience = opts.patience or max(8, budget[stage.name] // 3)
        x0 = _start_point(study)
        while True:
            left = [t for t in study.get_trials(deepcopy=False) if t.state == running]
            if not left:
                done, _why = _stage_done(study, budget[stage.name], patience)
                if done:
                    break
                n_told = len(_finished(study.get_trials(deepcopy=False)))
                n_started = len([t for t in study.get_trials(deepcopy=False)])
                k = min(opts.batch, budget[stage.name] - n_started)
                sigma0 = opts.final_sigma0 if opts.polish_only else None
                study.sampler = _sampler(stage, _batch_seed(opts.sampler_seed, index, n_told), x0, sigma0)
                left = []
                for _ in range(k):
                    trial = study.ask()
                    for name, (lo, hi, log) in moves.items():
                        trial.suggest_float(name, lo, hi, log=log)
                    left.append((trial.number, trial._trial_id, dict(trial.params)))
            else:
                left = [(t.number, t._trial_id, dict(t.params)) for t in left]
            left.sort(key=lambda t: t[0])
            batch = [{**fixed, **{n: float(p[n]) for n in moves}} for _, _, p in left]
            t0 = time.perf_counter()
            results = evaluate_batch([(opts.controller, g, sc) for g in batch])
            wall = (time.perf_counter() - t0) / max(1, len(batch))
            for t, g, res in zip(left, batch, results, strict=True):
                value = _tell(study, t, g, res, chatter0, {"batch_wall_s": wall})
                if on_trial:
                    on_trial({"stage": stage.name, "number": t[0], "value": value, **res})
        tuned.update(stage.moves)
        b = _best(study)
        if b is not None:
            gains.update(b.user_attrs["r"]["gains"])


# ---------------------------------------------------------------------------- the whole


def _proc_evaluator(opts: TuneOptions, out_dir: str):
    if opts.serve is not None:
        from hil.rig.serve_trials import ServeEvaluator, ServeTrialError

        try:
            return ServeEvaluator(opts.serve, Path(out_dir) / "serve")
        except (ServeTrialError, ValueError) as exc:
            raise TuneError(str(exc)) from exc
    if opts.config is None:
        return None
    return rig_evaluator(opts.config, Path(out_dir), opts.time_guard_s)[0]


def _serve_stats(ev: Any) -> dict[str, Any]:
    """What a live rig's evaluator counted (tune.json's `serve`)."""
    return {"trials": ev.trials, "rig_restarts": ev.restarts, "trial_wall_s": ev.trial_wall_s}


def _pool_init() -> None:
    import warnings as _w

    from hil.science import sim

    _w.simplefilter("ignore")
    sim.warmup()


def _pool_eval(item: tuple[str, dict[str, float], Any]) -> dict[str, Any]:
    return evaluate_many(*item)


class EvalPool:
    """Where the trials of a batch run: in this process (workers = 1) or in a pool of
    `workers` processes (spawn: each imports what the parent's sys.path finds, so a law loaded
    from a file or a plugin folder is found there too). `map` returns the results in the
    order of the items, whatever process ran which: the tune does not depend on it."""

    def __init__(self, workers: int = 1) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 64:
            raise TuneError(f"workers = {workers!r}: an integer in [1, 64]")
        self.workers = workers
        self._pool = None

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        if self.workers == 1 or len(items) <= 1:
            return [fn(i) for i in items]
        if self._pool is None:
            import multiprocessing as mp

            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=_pool_init)
        return self._pool.map(fn, items, chunksize=1)

    def evaluate_batch(self, items: list[tuple[str, dict[str, float], Any]]) -> list[dict[str, Any]]:
        return self.map(_pool_eval, items)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> EvalPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


def tune(
    opts: TuneOptions,
    out_dir: str | Path,
    *,
    workers: int = 1,
    progress: bool = True,
    figures: bool = True,
    pool: EvalPool | None = None,
) -> dict[str, Any]:
    """Run (or continue) the staged study (`run_study`: one driver, batches of asks evaluated
    by `workers` processes, or by `pool`), then write tune.json, gains.toml and the plots into
    `out_dir`. Returns the tune.json document. The same options give the same document with
    any number of workers (the wall time and the worker count aside).

    With `opts.restarts` = R > 1 (multi-start), the procedure runs R times in out_dir/r<k>
    (sampler seeds R seed + k: the restarts of two tunes never share a seed) and the restart
    with the best training objective is the tune's result; tune.json lists every restart.
    With `opts.final_polish` = F > 0 as well, F more trials of one CMA-ES over every searched
    gain start at that best restart's gains (out_dir/final, seed FINAL_SEED_BASE + seed; its
    first trial is those gains, so it ends no worse) and its best is the tune's result."""
    if opts.restarts > 1:
        return _tune_restarts(opts, out_dir, workers=workers, progress=progress, figures=figures, pool=pool)
    return _tune_once(opts, out_dir, workers=workers, progress=progress, figures=figures, pool=pool)


def _tune_restarts(
    opts: TuneOptions, out_dir: str | Path, *, workers, progress, figures, pool
) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    own = pool is None
    pl = EvalPool(workers) if own else pool
    docs = []
    final = None
    ev = _proc_evaluator(opts, str(out)) if opts.serve is not None else None  # one rig for all
    try:
        for k in range(opts.restarts):
            sub = dataclasses.replace(
                opts,
                restarts=1,
                final_polish=0,
                sampler_seed=opts.restarts * opts.sampler_seed + k,
                tag=f"{opts.tag}:r{k}",
            )
            docs.append(
                _tune_once(sub, out / f"r{k}", progress=progress, figures=False, pool=pl, evaluator=ev)
            )
        ok = [d for d in docs if d["best"] is not None]
        if ok and opts.final_polish:
            top = min(ok, key=lambda d: d["best"]["objective"])
            sub = dataclasses.replace(
                opts,
                restarts=1,
                final_polish=0,
                trials=opts.final_polish,
                polish=0.0,
                polish_only=True,
                start_gains=dict(top["best"]["gains"]),
                sampler_seed=FINAL_SEED_BASE + opts.sampler_seed,
                tag=f"{opts.tag}:final",
            )
            final = _tune_once(sub, out / "final", progress=progress, figures=False, pool=pl, evaluator=ev)
    finally:
        if own:
            pl.close()
        if ev is not None:
            ev.close()
    best_k = docs.index(min(ok, key=lambda d: d["best"]["objective"])) if ok else None
    doc = dict(docs[best_k] if best_k is not None else docs[0])
    if final is not None and final["best"] is not None:
        # its first trial is the best restart's gains: never worse than that restart
        doc = dict(final)
        doc["final_polish"] = {
            "trials": final["trials"],
            "sampler_seed": FINAL_SEED_BASE + opts.sampler_seed,
            "start_objective": docs[best_k]["best"]["objective"],
            "objective": final["best"]["objective"],
            "stopped_by": final["stages"][0].get("stopped_by"),
        }
    doc["restarts"] = [
        {
            "restart": k,
            "sampler_seed": opts.restarts * opts.sampler_seed + k,
            "trials": d["trials"],
            "best": None
            if d["best"] is None
            else {x: d["best"][x] for x in ("objective", "rmse_x_mm", "gains")},
        }
        for k, d in enumerate(docs)
    ]
    doc["best_restart"] = best_k
    doc["trials"] = sum(d["trials"] for d in docs) + (final["trials"] if final is not None else 0)
    doc["budget_trials"] = opts.trials * opts.restarts + opts.final_polish
    doc["sampler_seed"] = opts.sampler_seed
    doc["wall_time_s"] = time.perf_counter() - t0
    doc["workers"] = pl.workers
    if ev is not None:
        doc["serve"] = _serve_stats(ev)
    write_outputs(doc, out, figures=figures)
    return doc


def _tune_once(
    opts: TuneOptions,
    out_dir: str | Path,
    *,
    workers: int = 1,
    progress: bool = True,
    figures: bool = True,
    pool: EvalPool | None = None,
    evaluator: Any = None,
) -> dict[str, Any]:
    from hil.science import sim

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not isinstance(workers, int) or not 1 <= workers <= 64:
        raise TuneError(f"workers = {workers!r}: an integer in [1, 64]")
    if opts.on_rig and (workers > 1 or (pool is not None and pool.workers > 1)):
        raise TuneError("a rig is one robot: its trials run one at a time (--workers 1)")
    sim.warmup()
    url = storage_url(opts, out)
    open_storage(url)  # fail early on a bad URL
    own_ev = evaluator is None
    ev = _proc_evaluator(opts, str(out)) if own_ev else evaluator  # and on a bad rig config
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.trials, desc=f"tune {opts.controller}{opts.tag}", unit="trial")
    best = [math.inf]

    def tick(info: dict[str, Any]) -> None:
        if bar is not None:
            if info.get("rmse_x_mm") is not None and not info.get("failed"):
                best[0] = min(best[0], info["rmse_x_mm"])
            bar.set_postfix_str(f"best RMSE_x {best[0]:.4f} mm")
            bar.update(1)

    t0 = time.perf_counter()
    own = pool is None
    pl = EvalPool(workers) if own else pool
    try:
        batch = None if opts.on_rig else pl.evaluate_batch
        run_study(opts, out, evaluate_batch=batch, evaluator=ev, on_trial=tick)
    except Exception as exc:
        from hil.rig.serve_trials import ServeTrialError

        if isinstance(exc, ServeTrialError):
            raise TuneError(str(exc)) from exc
        raise
    finally:
        if own:
            pl.close()
        if own_ev and hasattr(ev, "close"):
            ev.close()
    if bar is not None:
        bar.close()
    doc = summarize(opts, out)
    doc["wall_time_s"] = time.perf_counter() - t0
    doc["workers"] = pl.workers
    if opts.serve is not None:
        doc["serve"] = _serve_stats(ev)
    write_outputs(doc, out, figures=figures)
    return doc


def _scenario_label(opts: TuneOptions) -> str:
    if opts.config:
        return f"config:{opts.config}"
    return opts.serve.label() if opts.serve is not None else opts.scenario


def summarize(opts: TuneOptions, out_dir: str | Path) -> dict[str, Any]:
    """The tune.json document from the storage."""
    import optuna

    out = Path(out_dir)
    url = storage_url(opts, out)
    storage = open_storage(url)
    base = optuna.load_study(
        study_name=f"{opts.controller}:{opts.scenario}{opts.tag}:baseline", storage=storage
    )
    b0 = base.user_attrs["baseline"]
    stages_doc, history, overall = [], [], None
    budget = _stage_budget(opts, opts.stages())
    for s in opts.stages():
        entry: dict[str, Any] = {"name": s.name, "step": s.step, "text": s.text, "sets": s.sets}
        try:
            st = optuna.load_study(study_name=_study_name(opts, s), storage=storage)
        except KeyError:
            stages_doc.append({**entry, "status": "not started"})
            continue
        if s.measure:
            entry.update(st.user_attrs.get("measured", {}), derived=st.user_attrs.get("derived"))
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
            sampler=sampler_name(s),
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
        "scenario": f"config:{opts.config}"
        if opts.config
        else opts.serve.label()
        if opts.serve
        else opts.scenario,
        "scenario_def": None if opts.on_rig else [x.as_dict() for x in opts.scenario_list()],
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
