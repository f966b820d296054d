"""Scenarios (an OcpProblem plus a start and closed-loop settings) and the built-in sets.

TOML grid files are read by ``bench/define/grid.py``; seeded generators live in ``bench/define/generators.py``.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from mpcbench.bench.record import schema
from mpcbench.solvers.integrators import PLANT_METHODS
from mpcbench.solvers.problem import Obstacle, OcpProblem, ProblemError
from mpcbench.solvers.registry import PROFILES, WARM_STARTS

PI = math.pi
# A scenario name becomes part of file names (figures): letters, digits and ._+=- only,
# starting with a letter or digit, at most NAME_MAX characters.
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+=-]*")
NAME_MAX = 64
TEXT_MAX = 2000  # descriptions, variants, figure labels
# The paper's reference [1] (DESIGN.md): weights, |omega| <= pi/4, map limits |x|, |y| <= 2.
REFERENCE: dict[str, Any] = {
    "Q": (1.0, 5.0, 0.1),
    "R": (0.5, 0.05),
    "state_min": (-2.0, -2.0, -math.inf),
    "state_max": (2.0, 2.0, math.inf),
}
REFERENCE_NOTE = (
    "Q = diag(1, 5, 0.1), R = diag(0.5, 0.05), |omega| <= pi/4, |x|, |y| <= 2, no terminal cost "
    "and IPOPT max_iter 100 are taken from the paper's reference [1]; the paper does not state them."
)


_HARNESS_STEP_COLUMNS = frozenset(schema.dtypes(schema.STEP))  # a model's state may not take one's name
# the side studies a scenario may carry (``mpcbench.bench.studies`` makes their tables)
STUDY_NAMES = ("prediction_error", "scaling")


def check_studies(names: tuple[str, ...] | list[str], where: str = "studies") -> None:
    """Raise ``ValueError`` naming the first unknown study."""
    for name in names:
        if name not in STUDY_NAMES:
            raise ValueError(f"{where} = {name!r}: unknown study; known: {', '.join(STUDY_NAMES)}")


MAX_STEPS = 100_000  # a closed loop longer than this is a mistake, not a benchmark (and its steps would not fit)
# What the loop applies when a backend's answer is not there within its budget (``budget_ms``):
# the previous plan's next control, the last control applied again, or the iterate the solver's
# own limit stopped it at (when that arrived in time).
OVERRUN_POLICIES = ("previous-plan", "hold", "iterate")
MAX_BUDGET_MS = 1e5
MAX_DELAY = 50
# The closed-loop settings a robot lives with, left out of ``config`` at these values (ids made
# before they existed stay the same) and named in the scenario's assumptions otherwise.
# the settings the reference runs without (``Scenario.nominal``): they leave what certification judged as it was
BUDGET_KEYS = ("budget_ms", "on_overrun", "cpu_factor")
LIVED: dict[str, Any] = {"budget_ms": None, "on_overrun": "previous-plan", "cpu_factor": 1.0,
                         "process_noise": None, "measurement_noise": None, "noise_seed": 0,
                         "plant_params": (), "actuator_gain": None, "delay_steps": 0}


@dataclass(frozen=True, slots=True)
class Scenario:
    """One closed-loop task: an OCP, where the robot starts, and how the loop is run.

    Attributes
    ----------
    name : scenario name (built-in names follow the paper's figures)
    problem : the OCP handed to every backend
    start : initial plant state
    plant : how the simulated robot moves: ``"exact"`` (default: the closed-form flow, or
        ``"cvodes"``, CasADi's CVODES at tol 1e-12, for a model without one), ``"euler"`` or ``"rk4"``
    max_steps : closed-loop step limit (paper: 100)
    tol : stop when ``||x - goal||_2 <= tol`` (paper: 1e-2)
    stuck_window : end as ``stuck`` when the error has not dropped by ``stuck_tol`` over this
        many steps (0 disables)
    stuck_tol : see ``stuck_window`` [same units as the error]
    solvers : backends run when the user names none
    variant : label of a grid point (``""`` for the base scenario)
    seed : the generator seed that made this scenario (-1 for hand-written ones)
    figure : the paper figure this reproduces, if any
    description : one line
    assumptions : what the paper leaves open and we chose
    studies : side studies a run of this scenario carries (``bench/studies/__init__.py``); they do not
        change the episode, so they are not part of its configuration
    profile : the tolerance profile every backend runs under (``default``, ``high-accuracy``,
        ``low-accuracy``: each backend's record maps it to its solver's own options)
    warm_start : ``shifted`` (the previous solution shifted by one stage), ``previous`` (as
        it was) or ``cold`` (nothing), primal and, where the solver takes them, dual
    knob, knob_value : the generator parameter a difficulty sweep varies, and its value here
        (``""`` outside a sweep); implied by the problem, so not part of the configuration
    reference : the reference controller's outcome on this scenario (``bench/execute/certify.py``:
        status, steps, final_error, min_clearance, closed_loop_cost), or empty; derived from
        the configuration, so not part of it
    budget_ms : the compute budget of one step [ms] (``None``: none). Each backend gets its
        solver's own limit where it has one, and an answer that arrives later is not applied
    on_overrun : what is applied instead (``OVERRUN_POLICIES``); a horizon of misses in a row
        ends the loop as ``overrun``
    cpu_factor : measured step times are multiplied by it before the budget is applied: a
        model of a computer that many times slower
    process_noise, measurement_noise : standard deviations per state of the noise added to the
        plant's state after each step, and to the state the controller is given
    noise_seed : the seed of both noise sequences: every backend of a scenario meets the same
    plant_params : the plant's model parameters where they differ from the controller's
    actuator_gain : per control, the factor the actuators apply to the commanded control
    delay_steps : the control reaches the plant this many periods after it was computed
    track : a reference that moves (``bench/define/tracks.py``; a table as in TOML, or a
        ``Track``): the stage cost of node k follows the track's pose at time ``t + k dt``, the
        goal becomes its last pose, the start (when left at the origin) its first. The loop
        converges only once the track has ended; ``tracking_rms`` and ``tracking_max`` measure
        the position error along it

    """

    name: str
    problem: OcpProblem
    start: tuple[float, ...] = (0.0, 0.0, 0.0)
    plant: str = "exact"
    max_steps: int = 100
    tol: float = 1e-2
    stuck_window: int = 30
    stuck_tol: float = 1e-3
    solvers: tuple[str, ...] = ("ipopt-ms",)
    variant: str = ""
    seed: int = -1
    figure: str = ""
    description: str = ""
    assumptions: tuple[str, ...] = field(default_factory=tuple)
    studies: tuple[str, ...] = ()
    profile: str = "default"
    warm_start: str = "shifted"
    knob: str = ""
    knob_value: float = 0.0
    reference: tuple[tuple[str, Any], ...] = ()
    budget_ms: float | None = None
    on_overrun: str = "previous-plan"
    cpu_factor: float = 1.0
    process_noise: tuple[float, ...] | None = None
    measurement_noise: tuple[float, ...] | None = None
    noise_seed: int = 0
    plant_params: tuple[tuple[str, float], ...] = ()
    actuator_gain: tuple[float, ...] | None = None
    delay_steps: int = 0
    track: Any = None

    def __post_init__(self) -> None:
        check_name(self.name)
        for key in ("variant", "figure", "description"):
            value = getattr(self, key)
            if not isinstance(value, str) or len(value) > TEXT_MAX:
                raise ProblemError(key, value, f"expected a string of at most {TEXT_MAX} characters")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < -1:
            raise ProblemError("seed", self.seed, "expected a non-negative integer")
        for key in ("solvers", "assumptions", "studies"):
            value = getattr(self, key)
            if isinstance(value, str) or not all(isinstance(v, str) for v in value):
                raise ProblemError(key, value, "expected a list of strings")
        if not isinstance(self.problem, OcpProblem):
            raise ProblemError("problem", type(self.problem).__name__, "expected an OcpProblem")
        nx = self.problem.dynamics.nx
        model = self.problem.dynamics
        for name in (*model.states, *model.controls):  # a model's names become step columns
            if name in _HARNESS_STEP_COLUMNS or name.startswith("pred_"):
                raise ProblemError("model", self.problem.model, f"its state or control {name!r} would replace the "
                                   "harness's step column of that name; rename it")
        if self.track is not None:
            _follow(self)
        if (self.start is None or isinstance(self.start, str | bytes) or not hasattr(self.start, "__iter__")
                or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in self.start)):
            raise ProblemError("start", self.start, f"expected {nx} finite numbers")
        start = tuple(float(v) for v in self.start)
        if len(start) != nx or not all(math.isfinite(v) for v in start):
            raise ProblemError("start", list(self.start), f"expected {nx} finite numbers")
        object.__setattr__(self, "start", start)
        self.problem.check_free("start", start)
        if self.plant not in PLANT_METHODS:
            raise ProblemError("plant", self.plant, f"expected one of {', '.join(PLANT_METHODS)}")
        if self.plant == "exact" and self.problem.dynamics.exact_flow is None:
            # no closed form (unicycle-dyn): the most accurate plant there is, recorded as such
            object.__setattr__(self, "plant", "cvodes")
        for name, least, what in (("max_steps", 1, "a positive"), ("stuck_window", 0, "a non-negative")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not least <= value <= MAX_STEPS:
                raise ProblemError(name, value, f"must be {what} integer up to {MAX_STEPS}")
        for name in ("tol", "stuck_tol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ProblemError(name, value, "must be a positive finite number")
        object.__setattr__(self, "solvers", tuple(self.solvers))
        object.__setattr__(self, "assumptions", tuple(self.assumptions))
        object.__setattr__(self, "studies", tuple(self.studies))
        if self.profile not in PROFILES:
            raise ProblemError("profile", self.profile, f"expected one of {', '.join(PROFILES)}")
        if self.warm_start not in WARM_STARTS:
            raise ProblemError("warm_start", self.warm_start, f"expected one of {', '.join(WARM_STARTS)}")
        if isinstance(self.reference, dict):
            object.__setattr__(self, "reference", tuple(sorted(self.reference.items())))
        _check_lived(self)

    @property
    def reference_outcome(self) -> dict[str, Any]:
        """``reference`` as a dict (empty for a scenario that was not certified)."""
        return dict(self.reference)

    @property
    def label(self) -> str:
        """``name`` or ``name[variant]``."""
        return f"{self.name}[{self.variant}]" if self.variant else self.name

    def config(self) -> dict[str, Any]:
        """Everything that determines the episode's outcome, as plain data."""
        return {
            "name": self.name,
            "variant": self.variant,
            "seed": self.seed,
            "start": list(self.start),
            "plant": self.plant,
            "max_steps": self.max_steps,
            "tol": self.tol,
            "stuck_window": self.stuck_window,
            "stuck_tol": self.stuck_tol,
            "problem": self.problem.to_dict(),
            # only when they differ from the defaults, so that ids made before they existed hold
            **({"profile": self.profile} if self.profile != "default" else {}),
            **({"warm_start": self.warm_start} if self.warm_start != "shifted" else {}),
            **{k: _plain(getattr(self, k)) for k, neutral in LIVED.items() if getattr(self, k) != neutral
               and (k != "on_overrun" or self.budget_ms is not None)
               and (k != "noise_seed" or self.process_noise is not None or self.measurement_noise is not None)},
            **({"track": self.track.config()} if self.track is not None else {}),
        }

    def lived_notes(self) -> list[str]:
        """The closed-loop settings that differ from the nominal loop, one line each (the report's assumptions)."""
        notes = [self.track.describe()] if self.track is not None else []
        if self.budget_ms is not None:
            notes.append("A compute budget per step (budget_ms, named in the variant; measured times x "
                         f"cpu_factor): a late answer is not applied, the {self.on_overrun} policy's control is.")
        elif self.cpu_factor != 1.0:
            notes.append(f"Step times are scaled by cpu_factor = {self.cpu_factor:g}.")
        for key in ("process_noise", "measurement_noise"):
            if getattr(self, key) is not None:
                notes.append(f"{key} (std per state) {list(getattr(self, key))}, noise_seed {self.noise_seed}: "
                             "the same sequence for every backend.")
        if self.plant_params:
            notes.append(f"The plant's {dict(self.plant_params)} differ from the controller's model "
                         f"{dict(self.problem.model_params)}.")
        if self.actuator_gain is not None:
            notes.append(f"The actuators apply {list(self.actuator_gain)} x the commanded control.")
        if self.delay_steps:
            notes.append(f"Each control reaches the plant {self.delay_steps} period(s) after it was computed.")
        return notes

    @property
    def native_budget_s(self) -> float | None:
        """The budget the solver's own limits get on this machine [s]: ``budget_ms`` / ``cpu_factor``."""
        return self.budget_ms * 1e-3 / self.cpu_factor if self.budget_ms is not None else None

    def nominal(self) -> Scenario:
        """The scenario without its compute budget (the reference runs so, under the same noise and plant)."""
        return replace(self, budget_ms=None, on_overrun="previous-plan", cpu_factor=1.0)

    @property
    def track_steps(self) -> int:
        """The steps the track lasts (0 without one): from there the reference is its last pose."""
        return math.ceil(self.track.duration / self.problem.dt - 1e-9) if self.track is not None else 0

    def reference_states(self, steps: int) -> np.ndarray:
        """The state reference at times ``0, dt, ..., (steps + N) dt``, shape (steps + N + 1, nx).

        A track's pose in the model's position and heading, the goal's value in any other state;
        without a track, the goal repeated.
        """
        p, model = self.problem, self.problem.dynamics
        ref = np.tile(np.array(p.goal, dtype=float), (steps + p.horizon + 1, 1))
        if self.track is not None:
            pose = self.track.poses(np.arange(steps + p.horizon + 1) * p.dt)
            ref[:, list(model.position)] = pose[:, :2]
            ref[:, model.heading] = pose[:, 2]
        return ref

    def with_(self, **changes: Any) -> Scenario:
        """A copy with scenario and/or problem fields changed (validated again)."""
        problem_keys = {f.name for f in fields(OcpProblem)}
        prob = {k: v for k, v in changes.items() if k in problem_keys}
        rest = {k: v for k, v in changes.items() if k not in problem_keys}
        problem = replace(self.problem, **prob) if prob else self.problem
        return replace(self, problem=problem, **rest)


def _follow(sc: Scenario) -> None:
    """Validate ``track`` and make the goal its last pose, the start (``None`` or the origin) its first."""
    from mpcbench.bench.define import tracks

    track = tracks.parse(sc.track)
    object.__setattr__(sc, "track", track)
    p, model = sc.problem, sc.problem.dynamics
    if model.heading < 0:
        raise ProblemError("track", track.config(), f"model {p.model!r} has no heading state to follow")
    steps = sc.track_steps
    if sc.max_steps < steps:
        raise ProblemError("max_steps", sc.max_steps, f"the track lasts {track.duration:g} s, {steps} steps of "
                           f"dt {p.dt:g}: expected at least {steps}")
    first, last = track.poses(np.array([0.0, track.duration]))
    goal = list(p.goal)
    for i, v in zip((*model.position, model.heading), last, strict=True):
        goal[i] = float(v)
    object.__setattr__(sc, "problem", replace(p, goal=tuple(goal)))
    if sc.start is None or (len(sc.start) == model.nx and all(v == 0.0 for v in sc.start)):
        start = list(p.goal)
        for i, v in zip((*model.position, model.heading), first, strict=True):
            start[i] = float(v)
        object.__setattr__(sc, "start", tuple(start))


def _plain(value: Any) -> Any:
    """A closed-loop setting as plain data (``config``)."""
    if isinstance(value, tuple):
        return {k: v for k, v in value} if value and isinstance(value[0], tuple) else list(value)
    return value


def _positive(name: str, value: Any, most: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value <= most:
        most_text = f" up to {most:g}" if most < math.inf else ""
        raise ProblemError(name, value, f"expected a positive number{most_text}")
    return float(value)


def _per(sc: Scenario, name: str, n: int, what: str, least: float) -> None:
    """A per-state or per-control list (a single number: the same for each) of numbers >= ``least``."""
    value = getattr(sc, name)
    if value is None:
        return
    items = [value] * n if isinstance(value, int | float) and not isinstance(value, bool) else value
    if isinstance(items, str | bytes | dict) or not hasattr(items, "__iter__"):
        raise ProblemError(name, value, f"expected {n} numbers (one per {what}) or one number")
    items = list(items)
    if len(items) != n or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                  and math.isfinite(v) and v >= least for v in items):
        raise ProblemError(name, value, f"expected {n} finite numbers >= {least:g} (one per {what}) or one number")
    object.__setattr__(sc, name, tuple(float(v) for v in items))


def _check_lived(sc: Scenario) -> None:
    """Validate the closed-loop settings (``LIVED``), each error naming its field and value."""
    set_ = object.__setattr__
    if sc.budget_ms is not None:
        set_(sc, "budget_ms", _positive("budget_ms", sc.budget_ms, MAX_BUDGET_MS))
    if sc.on_overrun not in OVERRUN_POLICIES:
        raise ProblemError("on_overrun", sc.on_overrun, f"expected one of {', '.join(OVERRUN_POLICIES)}")
    set_(sc, "cpu_factor", _positive("cpu_factor", sc.cpu_factor, 1000.0))
    model = sc.problem.dynamics
    _per(sc, "process_noise", model.nx, "state", 0.0)
    _per(sc, "measurement_noise", model.nx, "state", 0.0)
    _per(sc, "actuator_gain", model.nu, "control", 0.0)
    for key in ("process_noise", "measurement_noise"):
        if getattr(sc, key) is not None and not any(getattr(sc, key)):
            set_(sc, key, None)  # all zeros is no noise
    if sc.actuator_gain is not None and all(g == 1.0 for g in sc.actuator_gain):
        set_(sc, "actuator_gain", None)
    seed = sc.noise_seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ProblemError("noise_seed", seed, "expected a non-negative integer")
    delay = sc.delay_steps
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= MAX_DELAY:
        raise ProblemError("delay_steps", delay, f"expected an integer from 0 to {MAX_DELAY}")
    set_(sc, "plant_params", _plant_params(sc))


def _plant_params(sc: Scenario) -> tuple[tuple[str, float], ...]:
    """``plant_params`` checked against the model's parameters, as sorted pairs (the model's own left out)."""
    params = sc.plant_params
    if isinstance(params, dict):
        params = tuple(params.items())
    if isinstance(params, str | bytes) or not all(isinstance(p, tuple | list) and len(p) == 2 for p in params):
        raise ProblemError("plant_params", sc.plant_params, "expected a table of model parameters")
    known = dict(sc.problem.dynamics.params)  # the controller's values
    out = {}
    for key, value in params:
        if key not in known:
            names = ", ".join(known) or "none"
            raise ProblemError("plant_params", dict(params), f"{key!r} is not a parameter of {sc.problem.model} "
                               f"(its parameters: {names})")
        out[str(key)] = _positive(f"plant_params.{key}", value, math.inf)
    return tuple(sorted((k, v) for k, v in out.items() if v != known[k]))


def check_name(name: Any) -> None:
    """Raise ``ProblemError`` unless ``name`` can name a scenario (and its files)."""
    if not isinstance(name, str) or not name:
        raise ProblemError("name", name, "every scenario needs a name")
    if len(name) > NAME_MAX:
        raise ProblemError("name", name, f"at most {NAME_MAX} characters")
    if not NAME_RE.fullmatch(name):
        raise ProblemError("name", name, "use letters, digits and . _ + = - only (it names files), "
                           "starting with a letter or digit")


def episode_id(scenario: Scenario, solver: str, version: str | None) -> str:
    """Stable id: a hash of the full configuration, the backend and the mpcbench version.

    With ``version=None`` the hash leaves the version out: the ``config_key`` by which
    ``mpcbench compare`` matches episodes of runs made by different versions.
    """
    payload: dict[str, Any] = {"scenario": scenario.config(), "solver": solver}
    if version is not None:
        payload["version"] = version
    blob = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


# -- built-in sets ---------------------------------------------------------------------------
def _paper(name: str, figure: str, description: str, assumptions: tuple[str, ...] = (),
           solvers: tuple[str, ...] = ("ipopt-ms",), **problem: Any) -> Scenario:
    # Sec. V-A: dt = 0.2 s, robot diameter = obstacle diameter = 0.2 m.
    base: dict[str, Any] = {"horizon": 30, "dt": 0.2, "integrator": "rk4", "robot_radius": 0.1,
                            **REFERENCE}
    base.update(problem)
    notes = (
        REFERENCE_NOTE,
        "The controller predicts with RK4: the paper uses RK4 'for longer N' and N >= 30 here.",
        "The plant integrates the unicycle exactly (closed form); the paper does not say.",
        *assumptions,
    )
    return Scenario(name=name, problem=OcpProblem(**base), figure=figure, description=description,
                    solvers=solvers, assumptions=notes)


def _builtin() -> dict[str, list[Scenario]]:
    v16: dict[str, Any] = {"u_min": (-1.6, -PI / 4), "u_max": (1.6, PI / 4)}
    v06: dict[str, Any] = {"u_min": (-0.6, -PI / 4), "u_max": (0.6, PI / 4)}
    fig7 = _paper("fig7", "Fig. 7", "multiple shooting, |v| <= 1.6, goal (1.8, 1.2, 0)",
                  goal=(1.8, 1.2, 0.0), **v16)
    obstacle = Obstacle(0.9, 0.6, 0.1)
    paper = [
        _paper("fig3", "Figs. 3-5", "single vs multiple shooting, |v| <= 1.6, goal (1.8, 1.2, pi)",
               solvers=("ipopt-ss", "ipopt-ms"), goal=(1.8, 1.2, PI), **v16),
        _paper("fig6", "Fig. 6", "multiple shooting, |v| <= 0.6, goal (1.8, 1.2, 0)",
               goal=(1.8, 1.2, 0.0), **v06),
        fig7,
        _paper("fig8-9", "Figs. 8-9", "single vs multiple shooting around one obstacle, N = 50",
               ("The obstacle position is not given in the paper: we put its centre at (0.9, 0.6), "
                "the midpoint of the straight segment from start to goal.",),
               solvers=("ipopt-ss", "ipopt-ms"), horizon=50, goal=(1.8, 1.2, PI / 2),
               u_min=(-1.6, -PI / 4), u_max=(0.6, PI / 4), obstacles=(obstacle,)),
        *[
            fig7.with_(name="euler-vs-rk4", variant=f"{integ}-N{n}", horizon=n, integrator=integ,
                       figure="Sec. II-B", studies=("prediction_error",),
                       description="fig7 closed loop with Euler or RK4 prediction as N grows")
            for integ in ("euler", "rk4")
            for n in (10, 20, 30, 50)
        ],
        fig7.with_(name="eq8-unweighted", figure="eq. (8)", Q=(1.0, 1.0, 1.0), R=(1.0, 1.0),
                   description="fig7 with the cost exactly as printed in eq. 8 (identity weights)"),
    ]
    paper += open_questions(next(sc for sc in paper if sc.name == "fig8-9"))
    mehrez_note = (REFERENCE_NOTE,
                   "As in the reference [1] workshop code: Euler prediction and an Euler plant "
                   "(its shift.m), N = 20 without and N = 14 with the obstacle, robot diameter "
                   "0.3, obstacle at (0.5, 0.5) of diameter 0.3.")
    mehrez = [
        Scenario("mehrez-free", OcpProblem(horizon=20, integrator="euler", goal=(1.5, 1.5, 0.0),
                                      u_min=(-0.6, -PI / 4), u_max=(0.6, PI / 4), **REFERENCE),
                 plant="euler", solvers=("ipopt-ss", "ipopt-ms"), figure="[1]",
                 assumptions=mehrez_note, description="reference [1] point stabilization, |v| <= 0.6"),
        Scenario("mehrez-obstacle",
                 OcpProblem(horizon=14, integrator="euler", goal=(1.5, 1.5, 0.0),
                            u_min=(-0.6, -PI / 4), u_max=(0.6, PI / 4),
                            obstacles=(Obstacle(0.5, 0.5, 0.15),), robot_radius=0.15, **REFERENCE),
                 plant="euler", solvers=("ipopt-ss", "ipopt-ms"), figure="[1]",
                 assumptions=mehrez_note, description="reference [1] with its obstacle at (0.5, 0.5)"),
    ]
    robots = _robots()
    return {"paper": paper, "mehrez": mehrez, "robots": robots, "robust": _robust(paper, robots),
            "tracking": _tracking(), "chain": _chain()}


ROBUST_NOISE: dict[str, Any] = {"process_noise": (0.003, 0.003, 0.01), "measurement_noise": (0.002, 0.002, 0.005),
                                "noise_seed": 1, "tol": 0.03}


def _robust(paper: list[Scenario], robots: list[Scenario]) -> list[Scenario]:
    """fig7, fig8-9 and the car through its gap as a robot lives them: noise and a plant unlike the model.

    The noise (the same sequence for every backend) keeps the error from settling below a few
    centimetres, so the loop stops at ``tol`` = 3 cm.
    """
    why = ("Robust set, this suite's choice: process noise std (3 mm, 3 mm, 0.01 rad) a step and measurement "
           "noise std (2 mm, 2 mm, 0.005 rad), noise_seed 1, tol 3 cm; the plant differs from the model as "
           "each scenario says.",)
    by_name = {sc.name: sc for sc in [*paper, *robots] if not sc.variant}
    made = []
    for name, plant, what in (
            ("fig7", {"actuator_gain": (0.9, 0.9)}, "the actuators deliver 90 % of the command"),
            ("fig8-9", {"actuator_gain": (0.9, 0.9), "delay_steps": 1},
             "the actuators deliver 90 % of the command, one period late"),
            ("bicycle-gap", {"plant_params": {"wheelbase": 0.33}},
             "the car's wheelbase is 0.33 m, the model's 0.3")):
        base = by_name[name]
        made.append(base.with_(name=f"{name}-robust", assumptions=(*base.assumptions, *why),
                               figure="robust", description=f"{name} with noise; {what}",
                               solvers=("ipopt-ms",), **ROBUST_NOISE, **plant))
    return made


def _tracking() -> list[Scenario]:
    """Following a moving reference: the figure eight with the unicycle and the car, a lane change with the car.

    The lemniscate (1 m half width, 20 s a lap, up to 0.44 m/s) stays inside the paper's map
    and the car's bounds (its tightest turn, radius 1 m, needs 0.29 rad of steering).
    """
    why = ("Tracking set, this suite's choice: dt 0.1 s, N = 20 (2 s ahead), Q = diag(20, 20, 1), "
           "R = diag(0.1, 0.1), the controls' reference zero; the track sets each node's reference pose.",)
    base: dict[str, Any] = {"horizon": 20, "dt": 0.1, "integrator": "rk4", "Q": (20.0, 20.0, 1.0), "R": (0.1, 0.1)}
    uni = {**base, "u_min": (-1.0, -PI / 2), "u_max": (1.0, PI / 2), "state_min": (-2.0, -2.0, -math.inf),
           "state_max": (2.0, 2.0, math.inf)}
    car = {**base, "model": "bicycle", "model_params": {"wheelbase": 0.3}, "u_min": (-0.5, -0.6),
           "u_max": (0.5, 0.6)}
    lemniscate = {"kind": "lemniscate", "size": 1.0, "period": 20.0}
    lane = {"kind": "lane-change", "start": [-1.5, 0.0], "speed": 0.4, "offset": 0.5, "at": 2.0, "over": 4.0,
            "duration": 10.0}
    made = [("lemniscate", uni, lemniscate, "the unicycle follows a figure eight (1 m half width, 20 s)"),
            ("lemniscate-bicycle", car, lemniscate, "the car follows the same figure eight"),
            ("lane-change-bicycle", car, lane, "the car changes lane: 0.5 m to the left over 4 s at 0.4 m/s")]
    return [Scenario(name, OcpProblem(**problem), track=track, max_steps=260, figure="tracking",
                     assumptions=why, solvers=("ipopt-ms",), description=what)
            for name, problem, track, what in made]


CHAIN_MASSES = range(2, 9)  # nx = 9 .. 45
CHAIN_WALL = -0.05  # [m]: the free masses stay at y >= this (a state bound)


def _chain() -> list[Scenario]:
    """The hanging chain of acados' benchmark, M = 2..8 moving masses: nx = 6 M - 3 grows, nu = 3 does not.

    The chain rests with its end at (1, 0, 0); it starts at rest with its end at (0.8, 0.2, 0.1)
    and is brought back. Its swings die out slowly (only the end is steered): the loop may take
    300 steps and is stuck only after 60 without progress. Weights as in acados' example (1 on
    every state, M + 1 on the end's position, 0.01 on the controls), |u| <= 1 m/s, the wall
    y >= -5 cm on the free masses.
    """
    from mpcbench.solvers.models import chain_rest

    why = ("Chain set, after acados' chain-of-masses benchmark: masses 0.033 kg, springs D = 1 N/m of rest length "
           "0.033 m, one end fixed at the origin, the other moved in velocity (|u| <= 1 m/s); dt 0.2 s, N = 20, "
           "RK4; Q = 1 on every state and M + 1 on the end's position, R = 0.01; a wall y >= -0.05 m on the free "
           "masses. It starts at rest with its end at (0.8, 0.2, 0.1), the goal is the rest state with its end at "
           "(1, 0, 0); the plant is CVODES.",)
    made = []
    for m in CHAIN_MASSES:
        nx = 6 * m - 3
        lo = [-math.inf] * nx
        for i in range(m - 1):
            lo[3 + 3 * i + 1] = CHAIN_WALL
        problem = OcpProblem(model="chain", model_params=(("masses", float(m)),), horizon=20, dt=0.2,
                             integrator="rk4", Q=(m + 1.0,) * 3 + (1.0,) * (nx - 3), R=(0.01, 0.01, 0.01),
                             u_min=(-1.0,) * 3, u_max=(1.0,) * 3, state_min=tuple(lo), state_max=(math.inf,) * nx,
                             u_ref=(0.0, 0.0, 0.0), goal=tuple(chain_rest(m, (1.0, 0.0, 0.0))), robot_radius=0.0)
        made.append(Scenario("chain", problem, start=tuple(chain_rest(m, (0.8, 0.2, 0.1))), variant=f"M={m}",
                             max_steps=300, stuck_window=60, figure="chain", assumptions=why,
                             solvers=("ipopt-ms",),
                             description=f"hanging chain, {m} moving masses (nx = {nx}, nu = 3)"))
    return made


TERMINAL_WEIGHT = (50.0, 50.0, 5.0)
SUBSTEPS = (1, 2, 3, 4)
PLACEMENT_ALONG = (0.3, 0.4, 0.5, 0.6, 0.7)  # obstacle centre: this fraction of the start-goal segment,
PLACEMENT_ACROSS = (-0.15, -0.05, 0.05, 0.15)  # moved this far [m] to its left (+) or right (-)


def placement_variant(along: float, across: float) -> str:
    """The variant name of one obstacle position of the placement study."""
    return f"t={along:.1f},d={across:+.2f}"


def open_questions(fig89: Scenario) -> list[Scenario]:
    """fig8-9 varied to answer what the paper leaves open (studies in the paper report).

    With a terminal cost: does the stall disappear, and do single and multiple shooting then
    differ? With obstacle substeps: the smallest k that keeps the path clear between samples,
    and its cost. Over obstacle positions near the start-goal segment: where single shooting
    gets stuck while multiple shooting converges (the paper's Figs. 8-9), if anywhere.
    """
    note = ("Open question, not in the paper: fig8-9 varied by mpcbench (terminal weight "
            f"P = diag{TERMINAL_WEIGHT}, obstacle substeps, obstacle positions).",)
    study = {"assumptions": (*fig89.assumptions, *note), "figure": "Figs. 8-9 (open)"}
    start, goal = np.array(fig89.start[:2]), np.array(fig89.problem.goal[:2])
    axis = (goal - start) / np.linalg.norm(goal - start)
    normal = np.array([-axis[1], axis[0]])
    obstacle = fig89.problem.obstacles[0]
    placements = []
    for t in PLACEMENT_ALONG:
        for d in PLACEMENT_ACROSS:
            cx, cy = start + t * (goal - start) + d * normal
            placements.append(fig89.with_(
                name="fig8-9-placement", variant=placement_variant(t, d),
                obstacles=(Obstacle(float(cx), float(cy), obstacle.radius),),
                description="fig8-9 with the obstacle moved along and across the start-goal segment", **study))
    return [
        fig89.with_(name="fig8-9-terminal", terminal_weight=TERMINAL_WEIGHT,
                    description="fig8-9 with a terminal cost", **study),
        *[fig89.with_(name="fig8-9-substeps", variant=f"k={k}", obstacle_substeps=k, solvers=("ipopt-ms",),
                      description="fig8-9 with the obstacle kept out at k points inside each interval", **study)
          for k in SUBSTEPS],
        *placements,
    ]


def _robots() -> list[Scenario]:
    """Scenarios of the other models: a kinematic car, and the unicycle driven by accelerations.

    The car parks between two obstacles and threads a gap; the accelerated unicycle drives the
    paper's figs. 6 and 7 (its velocity bounds become state bounds).
    """
    car: dict[str, Any] = {"model": "bicycle", "model_params": {"wheelbase": 0.3}, "integrator": "rk4",
                           "dt": 0.2, "Q": (10.0, 10.0, 0.5), "R": (0.2, 0.2), "robot_radius": 0.12,
                           "terminal_weight": (200.0, 200.0, 20.0),
                           "u_min": (-0.5, -0.6), "u_max": (0.5, 0.6)}
    slot = (Obstacle(-0.55, 0.0, 0.2), Obstacle(0.55, 0.0, 0.2))
    dyn: dict[str, Any] = {"model": "unicycle-dyn", "integrator": "rk4", "dt": 0.2, "horizon": 30,
                           "Q": (1.0, 5.0, 0.1, 0.5, 0.5), "R": (0.1, 0.05),
                           "u_min": (-1.0, -2.0), "u_max": (1.0, 2.0), "goal": (1.8, 1.2, 0.0, 0.0, 0.0)}
    why = ("The bicycle's wheelbase 0.3 m, steering |delta| <= 0.6 rad, |v| <= 0.5 m/s and the terminal "
           "weight are this suite's choice, not the paper's.",)
    dyn_why = (REFERENCE_NOTE, "Acceleration limits |a| <= 1 m/s^2, |alpha| <= 2 rad/s^2 and the weights on "
               "v and omega (0.5) are this suite's choice; the plant is CVODES at tol 1e-12 (no closed form).")
    return [
        Scenario("bicycle-park", OcpProblem(horizon=40, goal=(0.0, 0.0, 0.0), obstacles=slot, **car),
                 start=(0.9, 0.55, 0.0), max_steps=120, figure="robots", assumptions=why,
                 solvers=("ipopt-ms",),
                 description="kinematic car: reverse parallel parking into a slot between two obstacles"),
        Scenario("bicycle-gap", OcpProblem(horizon=30, goal=(1.4, 0.0, 0.0),
                                           obstacles=(Obstacle(0.0, 0.36, 0.2), Obstacle(0.0, -0.36, 0.2)),
                                           **car),
                 start=(-1.4, 0.2, 0.0), figure="robots", assumptions=why, solvers=("ipopt-ms",),
                 description="kinematic car through a gap 0.32 m wide (its diameter: 0.24 m)"),
        Scenario("dyn-fig6", OcpProblem(state_min=(-2.0, -2.0, -math.inf, -0.6, -PI / 4),
                                        state_max=(2.0, 2.0, math.inf, 0.6, PI / 4), **dyn),
                 start=(0.0, 0.0, 0.0, 0.0, 0.0), figure="Fig. 6 (accelerations)", assumptions=dyn_why,
                 solvers=("ipopt-ms",), description="fig6 with acceleration inputs, |v| <= 0.6 as a state bound"),
        Scenario("dyn-fig7", OcpProblem(state_min=(-2.0, -2.0, -math.inf, -1.6, -PI / 4),
                                        state_max=(2.0, 2.0, math.inf, 1.6, PI / 4), **dyn),
                 start=(0.0, 0.0, 0.0, 0.0, 0.0), figure="Fig. 7 (accelerations)", assumptions=dyn_why,
                 solvers=("ipopt-ms",), description="fig7 with acceleration inputs, |v| <= 1.6 as a state bound"),
    ]


BUILTIN_SETS: dict[str, list[Scenario]] = _builtin()


def builtin_names() -> list[str]:
    """Every built-in scenario name (variants share their scenario's name)."""
    return list(dict.fromkeys(s.name for group in BUILTIN_SETS.values() for s in group))


def builtin(name: str) -> list[Scenario]:
    """The scenarios (all variants) registered under ``name``, or a whole set's."""
    found = [s for group in BUILTIN_SETS.values() for s in group if s.name == name]
    if not found and name in BUILTIN_SETS:
        return list(BUILTIN_SETS[name])
    if not found:
        import difflib

        known = builtin_names() + list(BUILTIN_SETS)
        close = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(known)}"
        raise ProblemError("scenario", name, f"unknown scenario{hint}")
    return found
