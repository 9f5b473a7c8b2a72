"""The control-law API: what a law declares, and what it must do in the 1 kHz loop.

A law is a class:

    @dataclass(frozen=True)
    class MyGains:
        kp: float = gain(400.0, 0.0, 1e5, "proportional gain [N m/rad]", scale="log")

    class MyLaw(Law):
        name = "my_law"
        Gains = MyGains
        diagnostics = (Signal("s", "rad/s", "sliding variable"),)

        def reset(self, t, q_d, qd_d, qdd_d, q, qd):
            ...                                   # zero the law's own state
        def step(self, t, q_d, qd_d, qdd_d, q, qd, dt):
            self.tau[:] = ...                     # write the torque [N m] ...
            self.diag[0] = ...                    # ... and each declared diagnostic, per joint

and it is found by `[controller] kind = "pkg.mod:MyLaw"`, or by an entry point in the group
`hil.controllers`. The paper's laws (RISE, TVF-RISE, PD, the model feedforward) are written
against this same API and registered the same way (`hil.control.laws.registry`).

The contract (ros2_control's and Gymnasium's, for a 1 kHz loop in Python):
- time and dt are passed in, never read; the law never gets the bus or the drives, only arrays;
- every buffer is allocated before the loop: the base class allocates `tau` (3,) and `diag`
  (n_diagnostics, 3); a law allocates its own state in `setup`, called once at construction;
- `step` writes `tau` and `diag` in place and returns nothing; the caller reads them;
- the first `step` after `reset` is at the same instant as the reset (t = t0);
- an exception, a non-finite torque or a step over the compute budget is a fault of the run
  (a controlled stop, `hil.control.loop`), never a crash.

A law may also offer a compiled form (`kernels`, numba) for the fast paths (the direct
closed loop of `hil.science.sim`, tuning): two njit functions of fixed signatures over a
float64 parameter vector and a float64 state array. The Python `step` stays the reference;
`tests/hil/test_laws.py` runs both on the same samples for every law that has them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

__all__ = [
    "GainError",
    "GainWarning",
    "Kernels",
    "Law",
    "LawError",
    "SetFromMeasured",
    "Signal",
    "TuningStage",
    "check_gains_in_range",
    "check_law_class",
    "gain",
    "gain_specs",
    "warn_gain",
]

_IDENT = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
Scale = Literal["linear", "log"]


class GainError(ValueError):
    """A gain set that cannot be used (wrong type, non-finite, out of range, unknown name)."""


class GainWarning(UserWarning):
    """A gain set outside the range for which the law's stability analysis holds."""


class LawError(TypeError):
    """A law class that breaks the API (a bad declaration); raised when it is loaded."""


@dataclass(frozen=True)
class Signal:
    """A per-joint diagnostic a law writes every step: one row of `Law.diag`, one record
    column per joint (`diag_<name>_<j>`), one dashboard panel.

    role "gain": a gain that evolves (the paper's Figs 9-10): drawn in the gain panels, and
    only where the law ran (NaN elsewhere in the record). `against`: the name of another
    diagnostic that is this one's argument (K_s(e2) against e2): the dashboard and the report
    then also draw it versus that argument (panel (b) of the paper's Figs 9-10)."""

    name: str
    unit: str
    help: str = ""
    role: Literal["signal", "gain"] = "signal"
    against: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _IDENT.match(self.name):
            raise LawError(f"Signal name {self.name!r}: lower-case letters, digits and '_' (at most 32)")
        if not isinstance(self.unit, str):
            raise LawError(f'Signal {self.name!r}: unit must be a string ("1" for none)')
        if self.role not in ("signal", "gain"):
            raise LawError(f"Signal {self.name!r}: role {self.role!r}, one of 'signal', 'gain'")

    def as_dict(self) -> dict[str, str]:
        return {
            "name": self.name,
            "unit": self.unit,
            "help": self.help,
            "role": self.role,
            "against": self.against,
        }


def gain(
    default: float,
    lo: float,
    hi: float,
    help: str,
    *,
    scale: Scale = "linear",
    unit: str = "",
    max_rate: float | None = None,
    search: tuple[float, float] | None = None,
) -> Any:
    """A gain field of a law's frozen Gains dataclass: its default, its accepted range (checked
    by `hil.config` with the key path, and the search space of `hil tune`), how to search it
    (`scale="log"` for gains that span decades; needs lo > 0 for the search), its unit, and the
    fastest change a live rig may make of it per second (`max_rate`, None: no limit).
    `search`: the interval `hil tune` searches when it is narrower than the accepted range
    (a log search needs a lower bound > 0)."""
    if scale not in ("linear", "log"):
        raise LawError(f"gain scale {scale!r}: 'linear' or 'log'")
    if not lo <= default <= hi:
        raise LawError(f"gain default {default!r} outside its range [{lo}, {hi}]")
    if search is not None and not (lo <= search[0] < search[1] <= hi):
        raise LawError(f"gain search interval {search!r} must lie within its range [{lo}, {hi}]")
    meta = {
        "range": (lo, hi),
        "help": help,
        "scale": scale,
        "unit": unit,
        "max_rate": max_rate,
        "search": search,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class GainSpec:
    name: str
    default: Any
    lo: float | None
    hi: float | None
    scale: Scale
    unit: str
    help: str
    max_rate: float | None
    search: tuple[float, float] | None = None

    @property
    def search_range(self) -> tuple[float, float] | None:
        """The interval `hil tune` searches: `search` if declared, else the accepted range;
        None when it cannot be searched (not a number, an open bound, a log scale from 0)."""
        if not isinstance(self.default, int | float) or isinstance(self.default, bool):
            return None
        lo, hi = self.search if self.search is not None else (self.lo, self.hi)
        if lo is None or hi is None or not lo < hi or (self.scale == "log" and lo <= 0.0):
            return None
        return float(lo), float(hi)

    @property
    def tunable(self) -> bool:
        return self.search_range is not None


@functools.lru_cache(maxsize=256)
def gain_specs(gains_cls: type) -> tuple[GainSpec, ...]:
    """The declared gains of a law's Gains dataclass, in order (cached: a class's declaration
    does not change; tuning builds a law per trial)."""
    out = []
    for f in dataclasses.fields(gains_cls):
        md = f.metadata
        lo, hi = md.get("range", (None, None))
        default = f.default if f.default is not dataclasses.MISSING else None
        out.append(
            GainSpec(
                name=f.name,
                default=default,
                lo=lo,
                hi=hi,
                scale=md.get("scale", "linear"),
                unit=md.get("unit", ""),
                help=md.get("help", ""),
                max_rate=md.get("max_rate"),
                search=md.get("search"),
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class SetFromMeasured:
    """A computed tuning step: set gain `gain` to `fraction` times the largest |value| of the
    diagnostic `diagnostic` measured over the tracking cycles of the best gains so far (at
    least `floor`). TVF-RISE step 4 (section 5.3.2): delta1 = (e2)max / 2."""

    gain: str
    diagnostic: str
    fraction: float = 0.5
    floor: float = 1e-6


@dataclass(frozen=True)
class TuningStage:
    """One step of a law's own tuning procedure (`Law.tuning`, a tuple of these), run in order
    by `hil tune`; a law without one gets a single search over its tunable gains.

    `moves`: gain -> (lo, hi, log): the gains this step searches and their intervals (a gain
    an earlier step searched is searched again near its best); `sets`: gains fixed here for
    this and the later steps; `start`: where the search starts (else the best so far);
    `share`: this step's share of the trial budget; `measure`: a computed step (no search);
    `sampler`: "tpe", "cmaes" (started at the step's start point), or "auto" (TPE for one or
    two gains, CMA-ES for more)."""

    name: str
    step: str = ""
    text: str = ""
    moves: dict[str, tuple[float, float, bool]] = field(default_factory=dict)
    sets: dict[str, float] = field(default_factory=dict)
    share: float = 0.0
    start: dict[str, float] = field(default_factory=dict)
    measure: tuple[SetFromMeasured, ...] = ()
    sampler: Literal["auto", "tpe", "cmaes"] = "auto"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _IDENT.match(self.name):
            raise LawError(f"TuningStage name {self.name!r}: lower-case letters, digits and '_'")
        if self.sampler not in ("auto", "tpe", "cmaes"):
            raise LawError(f"TuningStage {self.name}: sampler {self.sampler!r}: 'auto', 'tpe' or 'cmaes'")
        for k, v in self.moves.items():
            if len(v) != 3 or not v[0] < v[1] or (v[2] and v[0] <= 0.0):
                raise LawError(
                    f"TuningStage {self.name}: moves[{k!r}] = {v!r}: (lo < hi, log), lo > 0 if log"
                )
        if self.moves and not self.share > 0.0:
            raise LawError(f"TuningStage {self.name}: a searching step needs a share > 0")
        if self.moves and self.measure:
            raise LawError(f"TuningStage {self.name}: a step either searches or measures, not both")

    @property
    def searches(self) -> bool:
        return bool(self.moves)


# One registry for every gain warning, at one fixed location: Python's "default" filter then
# shows a message once, however many copies of a gain set are built (the config loader builds
# it, each dataclasses.replace rebuilds it). A changed filter (pytest.warns, catch_warnings)
# resets the registry, so each test still sees its warning.
_WARNING_REGISTRY: dict = {}


def warn_gain(msg: str) -> None:
    """Warn (GainWarning) of gains outside the law's stability conditions (name the equation)."""
    warnings.warn_explicit(
        msg, GainWarning, filename=__file__, lineno=0, module=__name__, registry=_WARNING_REGISTRY
    )


def check_gains_in_range(gains: Any) -> None:
    """GainError for a gain that is not a finite number within its declared range (what the
    config loader checks too; here for gains built in code)."""
    for spec in gain_specs(type(gains)):
        v = getattr(gains, spec.name)
        if isinstance(spec.default, bool) or not isinstance(spec.default, int | float):
            continue
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise GainError(f"{type(gains).__name__}.{spec.name} must be a number, got {v!r}")
        if not math.isfinite(v):
            raise GainError(f"{type(gains).__name__}.{spec.name} must be finite, got {v!r}")
        if (spec.lo is not None and v < spec.lo) or (spec.hi is not None and v > spec.hi):
            raise GainError(
                f"{type(gains).__name__}.{spec.name} = {v!r} is outside its range [{spec.lo}, {spec.hi}]"
            )


@dataclass(frozen=True)
class Kernels:
    """A law's compiled form: numba njit functions (cache=True) of these signatures.

        reset(p, state, t, q_d, qd_d, qdd_d, q, qd) -> None
        step(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag) -> None

    p: the law's float64 parameter vector (`Law.kernel_params`), state: its float64 state
    array (`Law.kernel_state`), vectors (3,), tau (3,), diag (n_diagnostics, 3) written in
    place, exactly as `Law.reset` / `Law.step` do."""

    reset: Callable[..., None]
    step: Callable[..., None]


class Law:
    """Base class of a control law (see the module docstring for the contract).

    Class attributes a law declares: `name`, `Gains` (a frozen dataclass of `gain` fields),
    `diagnostics` (a tuple of `Signal`), optionally `kernels` (+ `kernel_params` and
    `kernel_state`) and `tuning` (the law's own search procedure for `hil tune`: a tuple of
    `TuningStage`; None: one search over the gains' declared ranges). `wraps = True` marks a
    law that wraps another (`inner`)."""

    name: ClassVar[str] = ""
    Gains: ClassVar[type] = type(None)
    diagnostics: ClassVar[tuple[Signal, ...]] = ()
    kernels: ClassVar[Kernels | None] = None
    tuning: ClassVar[tuple[TuningStage, ...] | None] = None
    wraps: ClassVar[bool] = False

    def __init__(self, gains: Any = None, *, params: Any = None) -> None:
        check_law_class(type(self))
        if gains is None:
            gains = self.Gains()
        if not isinstance(gains, self.Gains):
            raise GainError(f"{self.name} needs {self.Gains.__name__}, got {type(gains).__name__}")
        check_gains_in_range(gains)
        self.gains = gains
        self.params = params  # hil.robot.model.DeltaParams of [robot] (None: the law needs none)
        self.tau = np.zeros(3)
        self.diag = np.full((len(self.diagnostics), 3), math.nan)
        self.setup()

    # ------------------------------------------------------------------ the law's own
    def setup(self) -> None:
        """Allocate the law's state (called once, from __init__, after `gains` and `params`)."""

    def reset(
        self, t: float, q_d: np.ndarray, qd_d: np.ndarray, qdd_d: np.ndarray, q: np.ndarray, qd: np.ndarray
    ) -> None:
        """Start at t0 from these samples (zero integrals, latch initial conditions)."""
        raise NotImplementedError

    def step(
        self,
        t: float,
        q_d: np.ndarray,
        qd_d: np.ndarray,
        qdd_d: np.ndarray,
        q: np.ndarray,
        qd: np.ndarray,
        dt: float,
    ) -> None:
        """Write the torque of this sample into `self.tau` [N m] and the diagnostics into
        `self.diag` (row i: `diagnostics[i]`, per joint). dt: time since the previous sample
        [s] (the first step after reset is at t0: dt is the nominal period there)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ compiled form
    def kernel_params(self) -> np.ndarray:
        """The float64 parameter vector of the compiled form (default: the gains in order)."""
        return np.array([float(getattr(self.gains, s.name)) for s in gain_specs(self.Gains)])

    def kernel_state(self) -> np.ndarray:
        """The float64 state array of the compiled form (this object's own: a compiled loop
        leaves it where the Python loop would)."""
        raise NotImplementedError(f"{self.name} declares kernels but no kernel_state")

    def fast_step(self) -> Callable[[float, Any, Any, Any, Any, Any, float], None]:
        """What a loop calls every cycle, `step`'s signature: the compiled form bound to this
        object's buffers when the law has one (one numba call, about a microsecond), else
        `step` itself. Bind it after `reset`-independent set-up; the state is shared, so
        `reset` (Python) and the compiled step may be mixed. The parameter vector it binds is
        this object's own (`_kernel_p`): `set_gains` rewrites it in place."""
        k = self.kernels
        if k is None:
            return self.step
        p = self.__dict__.get("_kernel_p")
        if p is None:
            p = self._kernel_p = np.array(self.kernel_params(), dtype=np.float64)
        kstep, state, tau, diag = k.step, self.kernel_state(), self.tau, self.diag

        def step(t: float, q_d: Any, qd_d: Any, qdd_d: Any, q: Any, qd: Any, dt: float) -> None:
            kstep(p, state, t, q_d, qd_d, qdd_d, q, qd, dt, tau, diag)

        return step

    # ------------------------------------------------------------------ live changes
    def live_gains(self) -> tuple[GainSpec, ...]:
        """The numeric gains of this law object, in the record's `gains` order (a wrapper's are
        its inner law's): what a live rig may change."""
        return tuple(
            s
            for s in gain_specs(type(self.gains))
            if isinstance(s.default, int | float) and not isinstance(s.default, bool)
        )

    def gain_vector(self, out: np.ndarray) -> None:
        """Write the numeric gains in force into out[: len(live_gains())] (no allocation)."""
        g = self.gains
        for i, s in enumerate(self.live_gains()):
            out[i] = getattr(g, s.name)

    def with_gains(self, changes: dict[str, float]) -> Any:
        """The Gains object of the gains in force with `changes` applied, validated as the
        config validates them (declared ranges, the Gains' own checks); GainError naming the
        gain otherwise. Changes nothing."""
        specs = {s.name: s for s in self.live_gains()}
        for name, v in changes.items():
            if name not in specs:
                raise GainError(f"{self.name} has no gain {name!r} (its gains: {', '.join(specs)})")
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise GainError(f"{name}: {v!r} is not a finite number")
            sp = specs[name]
            if (sp.lo is not None and v < sp.lo) or (sp.hi is not None and v > sp.hi):
                raise GainError(f"{name}: {v!r} is out of range, accepted a number in [{sp.lo}, {sp.hi}]")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", GainWarning)  # the caller reports conditions
                return dataclasses.replace(self.gains, **{k: float(v) for k, v in changes.items()})
        except (TypeError, ValueError) as exc:  # the Gains' own __post_init__ checks
            raise GainError(f"{self.name}: {exc}") from exc

    def set_gains(self, gains: Any) -> None:
        """Make `gains` (a validated Gains object, `with_gains`) the gains in force from the next
        step on, keeping the law's state (its integrals go on: a live change is not a reset).
        The compiled form's bound parameter vector is rewritten in place."""
        if not isinstance(gains, type(self.gains)):
            raise GainError(f"{self.name} needs {type(self.gains).__name__}, got {type(gains).__name__}")
        self.gains = gains
        p = self.__dict__.get("_kernel_p")
        if p is not None:
            p[:] = self.kernel_params()

    def start_from(self, tau_now: np.ndarray) -> bool:
        """Called right after `reset` when a live rig hands the robot over to this law while a
        torque `tau_now` is applied: a law with an integral state may start it so that its first
        torque is `tau_now` (a bumpless transfer) and return True. The default returns False:
        the loop then blends from `tau_now` into the law's torque (`hil.control.service`)."""
        return False

    def warmup(self) -> None:
        """Compile (or load from numba's cache) the compiled form for the loop's argument types,
        on scratch copies of this law's buffers (its own state is left as it is)."""
        k = self.kernels
        if k is None:
            return
        p = self.kernel_params().copy()
        state = self.kernel_state().copy()
        tau, diag = self.tau.copy(), self.diag.copy()
        z = np.zeros(3)
        k.reset(p, state, 0.0, z, z, z, z, z)
        k.step(p, state, 0.0, z, z, z, z, z, 1e-3, tau, diag)

    # ------------------------------------------------------------------ declarations
    def diagnostic_names(self) -> tuple[str, ...]:
        """The names of this law object's diagnostics (a wrapper's include its inner law's)."""
        return tuple(s.name for s in self.diagnostics)

    def declaration(self) -> dict[str, Any]:
        """This law object's declaration and gains in force (the run record's "law" entry)."""
        doc = type(self).describe()
        doc["name"] = self.name
        doc["diagnostics"] = [s.as_dict() for s in self.diagnostics]
        doc["gains_in_force"] = self.gains_dict()
        doc["class"] = f"{type(self).__module__}:{type(self).__qualname__}"
        return doc

    @classmethod
    def describe(cls) -> dict[str, Any]:
        """The declaration as plain data (the run record, telemetry schema, `hil controllers`)."""
        return {
            "name": cls.name,
            "gains": [
                {k: v for k, v in dataclasses.asdict(s).items() if v not in (None, "")}
                for s in gain_specs(cls.Gains)
            ],
            "diagnostics": [s.as_dict() for s in cls.diagnostics],
            "compiled": cls.kernels is not None,
        }

    def gains_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self.gains)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.gains!r})"


_CHECKED: set[type] = set()  # classes that passed check_law_class (a declaration is fixed)


def check_law_class(cls: type) -> None:
    """LawError naming what a law class gets wrong in its declaration."""
    if cls in _CHECKED:
        return
    _check_law_class(cls)
    _CHECKED.add(cls)


def _check_law_class(cls: type) -> None:
    where = f"{cls.__module__}.{cls.__qualname__}"
    if not isinstance(cls, type) or not issubclass(cls, Law):
        raise LawError(f"{where} is not a subclass of hil.control.laws.Law")
    if not isinstance(cls.name, str) or not _IDENT.match(cls.name.replace("+", "_")):
        raise LawError(f"{where}.name = {cls.name!r}: a lower-case identifier, e.g. 'computed_torque'")
    if not (dataclasses.is_dataclass(cls.Gains) and isinstance(cls.Gains, type)):
        raise LawError(f"{where}.Gains must be a frozen dataclass (of hil.control.laws.gain fields)")
    if not cls.Gains.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise LawError(f"{where}.Gains ({cls.Gains.__name__}) must be frozen: gains in force are immutable")
    if not isinstance(cls.diagnostics, tuple) or not all(isinstance(s, Signal) for s in cls.diagnostics):
        raise LawError(f"{where}.diagnostics must be a tuple of hil.control.laws.Signal")
    names = [s.name for s in cls.diagnostics]
    if len(set(names)) != len(names):
        raise LawError(f"{where}.diagnostics: names repeat: {names}")
    for s in cls.diagnostics:
        if s.against and s.against not in names:
            raise LawError(
                f"{where}.diagnostics: {s.name!r} is against {s.against!r}, which it does not declare"
            )
    if cls.step is Law.step or cls.reset is Law.reset:
        raise LawError(f"{where} must define reset(t, q_d, qd_d, qdd_d, q, qd) and step(..., dt)")
    if cls.kernels is not None and not isinstance(cls.kernels, Kernels):
        raise LawError(f"{where}.kernels must be a hil.control.laws.Kernels or None")
    if cls.tuning is not None:
        if not isinstance(cls.tuning, tuple) or not all(isinstance(s, TuningStage) for s in cls.tuning):
            raise LawError(f"{where}.tuning must be a tuple of hil.control.laws.TuningStage or None")
        gains = {f.name for f in dataclasses.fields(cls.Gains)}
        for st in cls.tuning:
            named = set(st.moves) | set(st.sets) | set(st.start) | {m.gain for m in st.measure}
            if named - gains:
                raise LawError(f"{where}.tuning step {st.name}: unknown gain(s) {sorted(named - gains)}")
            if {m.diagnostic for m in st.measure} - set(names):
                raise LawError(f"{where}.tuning step {st.name}: measures an undeclared diagnostic")
