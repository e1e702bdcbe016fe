"""Run programs of a session (SPEC section 2, steps 3, 4 and 7), shared by simulator and bridge.

A :class:`RunProgram` is one run sampled at ``ts_s``: at every sample the executor reads the
knee angle (deg, relative to rest), asks the program for the pulse width to deliver from this
sample on (:meth:`RunProgram.tick`) and lets one sample pass. Programs hold no clock and touch
no device, so the bridge can run them against a real-time clock behind its safety layer, and
:func:`execute` can run them offline against any :class:`~nmes.plant.Plant` as fast as the
plant integrates.

- :class:`StepTest` : constant PW for 4 s (one rho test step), Ts = 0.02 s.
- :class:`RhoSearch` : chooses the PW of successive step tests to find rho_min and rho_max.
- :class:`IdentificationRun` : random PW levels in [rho_min, rho_max], each held 4-7 s.
- :class:`ControlledRun` : RISE control of the sine or step reference at Ts = 0.005 s.
- :func:`closed_loop_segments` : the short, conservative RISE runs that follow the
  identification excitation, so that the model also sees the closed loop it will be tuned on.

"Angle reached" by a step test is the mean angle over its last second (:func:`angle_reached_deg`):
by then the activation has settled, and the mean rejects tremor and sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from nmes import paper, references
from nmes.control import STIMULATOR_PW_LIMIT_US, RiseController, RiseGains
from nmes.plant import THETA_MAX_DEG, THETA_MIN_DEG, Plant
from nmes.recordings import Recording
from nmes.references import Condition, Reference

FloatArray = npt.NDArray[np.float64]

OPEN_LOOP_TS_S = paper.OPEN_LOOP_TS_S
CONTROL_TS_S = paper.CONTROL_TS_S
STEP_TEST_S = 4.0
REACHED_WINDOW_S = 1.0
IDENTIFICATION_S = paper.IDENTIFICATION_RUN_S
HOLD_RANGE_S = (4.0, 7.0)
NEAR_LIMIT_FRACTION = 0.9
"""rho_max at or above this fraction of the stimulator limit (360 us) advises a higher current."""
DEFAULT_REST_S = 60.0
"""Rest (PW 0) after each rho step test (s): the muscle recovers from the 4 s contraction
(fatigue time constants of 7-15 s, recovery of 40-90 s in the presets, docs/plant.md), so the
next step's angle is not lowered by the previous one's fatigue."""
RHO_SEARCH_MAX_STEPS = 6
"""Step tests of the automatic rho search (:class:`RhoSearch`): up to theta_max within 3-4
steps, then refinement of both rho."""
CLOSED_LOOP_SEGMENT_S = 10.0
"""Length of one closed-loop identification segment (s): one sine period, a step's rise and
hold. Two of them add 20 s of stimulation to the session (issue 17's budget)."""
CLOSED_LOOP_SEGMENTS: tuple[tuple[str, RiseGains], ...] = (
    ("sine", RiseGains(1.0, 2.0, 30.0, 5.0)),
    ("step", RiseGains(2.0, 2.5, 20.0, 3.0)),
)
"""(reference, gains) of the closed-loop identification segments. Conservative gains: the
paper's first empirical set, and a set in the lower part of SPEC 5's box (alpha1, alpha2 and
ks low, so the loop neither chatters nor oscillates on a slow muscle). They put in the data
what an open-loop excitation never shows: a PW that reacts to the angle, fast PW changes down
to 0 us and up to the session's bound."""


class RunProgram(Protocol):
    """One run of a session, sampled at ``ts_s`` for ``duration_s``.

    Attributes
    ----------
    kind : "rho_test", "identification" or "controlled".
    ts_s : sample time (s); duration_s : planned length (s); the run has
        ``round(duration_s / ts_s)`` samples at t = k ts.
    """

    kind: str
    ts_s: float
    duration_s: float

    def reference_deg(self, t_s: float) -> float:
        """Reference angle at ``t_s`` (deg); 0.0 for open-loop runs, which have none."""
        ...

    def tick(self, t_s: float, angle_deg: float) -> float:
        """Take the sample at ``t_s`` (angle in deg) and return the PW (us) to deliver from now."""
        ...


def n_samples(program: RunProgram) -> int:
    """Number of samples of a program: round(duration / ts)."""
    return round(program.duration_s / program.ts_s)


def _sample_index(t_s: float, ts_s: float) -> int:
    return max(0, math.floor(t_s / ts_s + 1e-6))


def _check_condition(condition: str) -> str:
    try:
        return Condition(condition).value
    except ValueError:
        raise ValueError(f"unknown condition {condition!r}; expected one of "
                         f"{', '.join(c.value for c in Condition)}") from None


def _check_duration(duration_s: float, ts_s: float) -> float:
    if not (math.isfinite(duration_s) and duration_s >= ts_s):
        raise ValueError(f"duration_s must be a finite number >= ts_s={ts_s:g}, "
                         f"got {duration_s!r}")
    return float(duration_s)


def _check_pw(name: str, pw_us: float) -> float:
    if not (math.isfinite(pw_us) and 0.0 <= pw_us <= STIMULATOR_PW_LIMIT_US):
        raise ValueError(f"{name} must be in [0, {STIMULATOR_PW_LIMIT_US:g}] us, got {pw_us!r}")
    return float(pw_us)


class StepTest:
    """Constant pulse width for 4 s: one step of the rho_min / rho_max tests (open loop)."""

    kind = "rho_test"

    def __init__(self, pw_us: float, *, duration_s: float = STEP_TEST_S,
                 ts_s: float = OPEN_LOOP_TS_S) -> None:
        self.pw_us = _check_pw("pw_us", pw_us)
        self.ts_s = float(ts_s)
        self.duration_s = _check_duration(duration_s, self.ts_s)

    def reference_deg(self, t_s: float) -> float:
        """No reference in open loop: 0.0."""
        return 0.0

    def tick(self, t_s: float, angle_deg: float) -> float:
        """The step's constant PW."""
        return self.pw_us


@dataclass(frozen=True)
class PwLevel:
    """One level of the identification excitation: PW held from ``start_s`` for ``hold_s``."""

    start_s: float
    hold_s: float
    pw_us: float


class IdentificationRun:
    """Open-loop excitation for identification (SPEC section 2, step 4).

    Random PW levels drawn uniformly from [rho_min, rho_max] (integer us), each held for a
    random 4-7 s, 60 s in total (40 s SCI), at Ts = 0.02 s. Holds start and end on the sample
    grid, and the last hold also lasts 4-7 s: a schedule whose last hold would be shorter is
    drawn again from the same generator, so the schedule is a function of ``seed`` only.

    Attributes
    ----------
    levels : the levels in order; schedule_us : the PW of every sample (array).
    """

    kind = "identification"

    def __init__(self, rho_min_us: float, rho_max_us: float, condition: str, seed: int, *,
                 duration_s: float | None = None, ts_s: float = OPEN_LOOP_TS_S) -> None:
        self.rho_min_us = _check_pw("rho_min_us", rho_min_us)
        self.rho_max_us = _check_pw("rho_max_us", rho_max_us)
        if self.rho_max_us < self.rho_min_us:
            raise ValueError(f"rho_max_us={rho_max_us:g} is below rho_min_us={rho_min_us:g}")
        self.condition = _check_condition(condition)
        self.ts_s = float(ts_s)
        planned = IDENTIFICATION_S[self.condition] if duration_s is None else duration_s
        self.duration_s = _check_duration(planned, self.ts_s)
        if self.duration_s < HOLD_RANGE_S[0]:
            raise ValueError(f"duration_s must be at least one hold ({HOLD_RANGE_S[0]:g} s)")
        self.seed = int(seed)
        self.levels = self._draw_levels(np.random.default_rng(self.seed))
        n = round(self.duration_s / self.ts_s)
        schedule = np.empty(n)
        for level in self.levels:
            k0 = round(level.start_s / self.ts_s)
            schedule[k0:k0 + round(level.hold_s / self.ts_s)] = level.pw_us
        self.schedule_us: FloatArray = schedule

    def _draw_levels(self, rng: np.random.Generator) -> list[PwLevel]:
        n_total = round(self.duration_s / self.ts_s)
        lo, hi = (round(h / self.ts_s) for h in HOLD_RANGE_S)
        for _ in range(10_000):
            holds: list[int] = []
            while sum(holds) < n_total:
                holds.append(int(rng.integers(lo, hi + 1)))
            holds[-1] -= sum(holds) - n_total
            if holds[-1] >= lo or len(holds) == 1:
                break
        else:  # pragma: no cover - acceptance is about one draw in two
            raise RuntimeError("could not draw an identification schedule")
        levels, k = [], 0
        for hold in holds:
            pw = float(round(rng.uniform(self.rho_min_us, self.rho_max_us)))
            levels.append(PwLevel(k * self.ts_s, hold * self.ts_s, pw))
            k += hold
        return levels

    def reference_deg(self, t_s: float) -> float:
        """No reference in open loop: 0.0."""
        return 0.0

    def tick(self, t_s: float, angle_deg: float) -> float:
        """The scheduled PW of the sample at ``t_s`` (the last level after the end)."""
        k = min(_sample_index(t_s, self.ts_s), self.schedule_us.size - 1)
        return float(self.schedule_us[k])


class ControlledRun:
    """RISE control of the sine or step reference (SPEC section 2, step 7), Ts = 0.005 s.

    Parameters
    ----------
    controller : a :class:`~nmes.control.RiseController` with the run's gains, PW0 = rho_min
        and the session's upper bound; it is reset here, so one program is one run.
    reference : "sine" or "step".
    condition : "healthy" or "sci" (step height and default duration: 60 s / 30 s).
    duration_s : planned length (s); default per condition.

    Angles arrive in deg and are converted to rad for the controller.
    """

    kind = "controlled"

    def __init__(self, controller: RiseController, reference: str, condition: str,
                 duration_s: float | None = None) -> None:
        self.controller = controller
        try:
            self.reference = Reference(reference).value
        except ValueError:
            raise ValueError(f"unknown reference {reference!r}; expected sine or step") from None
        self.condition = _check_condition(condition)
        self.ts_s = float(controller.ts_s)
        planned = references.run_duration_s(self.condition) if duration_s is None else duration_s
        self.duration_s = _check_duration(planned, self.ts_s)
        grid = references.time_grid_s(self.duration_s, self.ts_s)
        # Tabulated once: a sample-grid lookup per tick instead of numpy on a scalar.
        self._ref_grid = references.reference_deg(self.reference, grid, self.condition).tolist()
        controller.reset()

    def reference_deg(self, t_s: float) -> float:
        """Reference angle (deg) at ``t_s``."""
        k = _sample_index(t_s, self.ts_s)
        if k < len(self._ref_grid) and abs(k * self.ts_s - t_s) < 1e-6:
            return float(self._ref_grid[k])
        return float(references.reference_deg(self.reference, t_s, self.condition))

    def tick(self, t_s: float, angle_deg: float) -> float:
        """One RISE step on the sample at ``t_s``; returns the PW (us)."""
        ref = self.reference_deg(t_s)
        return self.controller.step(math.radians(ref), math.radians(angle_deg))


def closed_loop_segments(rho_min_us: float, pw_upper_us: float, condition: str, *,
                         duration_s: float = CLOSED_LOOP_SEGMENT_S) -> list[ControlledRun]:
    """The closed-loop identification segments of a first session, in order.

    Each is an ordinary :class:`ControlledRun` (so the bridge runs it with its usual safety
    rules: PW in [0, ``pw_upper_us``], stop button, run length) of ``duration_s`` with the
    gains of :data:`CLOSED_LOOP_SEGMENTS`, PW0 = rho_min and the session's upper bound. Their
    recordings join the identification run as training data (role ``identification``).
    """
    _check_pw("rho_min_us", rho_min_us)
    _check_pw("pw_upper_us", pw_upper_us)
    return [ControlledRun(RiseController(*gains.as_tuple(), pw0_us=rho_min_us,
                                         pw_upper_us=pw_upper_us),
                          reference, condition, duration_s)
            for reference, gains in CLOSED_LOOP_SEGMENTS]


def execute(program: RunProgram, knee: Plant, *, name: str = "") -> Recording:
    """Run a program offline on a plant (e.g. the virtual knee) and return its recording.

    At each sample k (t = k ts): read the goniometer, ask the program for the PW, deliver it
    (the knee clamps it to [0, 400] us) and let ts pass. ``pw_us`` is the PW delivered during
    the sample; ``angle_deg`` the reading the program saw. The stimulation is switched off at
    the end.
    """
    n = n_samples(program)
    ts = program.ts_s
    t = [k * ts for k in range(n)]
    ref, angle, pw = [0.0] * n, [0.0] * n, [0.0] * n
    read, tick, set_pw, advance = knee.read_angle_deg, program.tick, knee.set_pw, knee.advance
    reference = program.reference_deg
    for k in range(n):
        theta = read()
        set_pw(tick(t[k], theta))
        ref[k] = reference(t[k])
        angle[k] = theta
        pw[k] = knee.pw_us
        advance(ts)
    knee.stop()
    return Recording(t_s=np.array(t), ref_deg=np.array(ref), angle_deg=np.array(angle),
                     pw_us=np.array(pw), name=name or program.kind)


def angle_reached_deg(recording: Recording, *, window_s: float = REACHED_WINDOW_S) -> float:
    """Angle reached by a step test: mean angle over its last ``window_s`` (deg)."""
    t = recording.t_s
    last = t >= t[-1] + recording.ts_s - window_s - 1e-9
    return float(np.mean(recording.angle_deg[last]))


PW_UPPER_HEADROOM_FRACTION = 0.15
PW_UPPER_HEADROOM_US = 20.0
"""The session's PW upper bound above rho_max (:func:`session_pw_upper_us`): 15 % plus 20 us."""


def session_pw_upper_us(rho_max_us: float) -> float:
    """The session's upper bound of the PW by default: headroom above rho_max, at most 400 us.

    ``rho_max_us * 1.15 + 20`` rounded to 1 us (half up), capped at the stimulator's limit.
    rho_max only just reaches theta_max on a rested muscle; as the quadriceps tires within a run the
    controller needs more charge to hold the same angle, and a bound at rho_max pins every gain
    set at the bound (the clinic then measures fatigue, not the gains). The one rule of the
    whole platform: the clinic's rho form and its API default, the in-silico study, the demo
    and the command line all take it, so the clinic runs what the study measured. A clinician
    may lower it for comfort; the session stores what was set, and the tuning uses that.
    """
    if not (math.isfinite(rho_max_us) and rho_max_us > 0):
        raise ValueError(f"rho_max_us must be a finite number > 0, got {rho_max_us!r}")
    # rounded half up (not Python's half to even), as the rho page's script rounds it
    bound = math.floor(rho_max_us * (1.0 + PW_UPPER_HEADROOM_FRACTION) + PW_UPPER_HEADROOM_US
                       + 0.5)
    return float(min(bound, STIMULATOR_PW_LIMIT_US))


@dataclass(frozen=True)
class RhoResult:
    """Outcome of the rho tests.

    Attributes
    ----------
    rho_min_us, rho_max_us : PW that extends the knee to theta_min and theta_max (us).
    points : every (pw_us, angle_reached_deg) tested, in order.
    near_limit : rho_max is within 10 % of the 400 us stimulator limit (or beyond reach):
        advise raising the current.
    """

    rho_min_us: float
    rho_max_us: float
    points: tuple[tuple[float, float], ...]
    near_limit: bool

    @property
    def advice(self) -> str:
        """A sentence for the clinician."""
        if self.near_limit:
            return (f"rho_max = {self.rho_max_us:.0f} us is close to the stimulator limit "
                    f"({STIMULATOR_PW_LIMIT_US:.0f} us): raise the current amplitude.")
        return f"rho_min = {self.rho_min_us:.0f} us, rho_max = {self.rho_max_us:.0f} us."


@dataclass
class RhoSearch:
    """Search for rho_min and rho_max with a bounded number of 4 s step tests.

    Strategy (deterministic, no randomness), adaptive so that theta_max is reached within a
    few steps whatever the leg's threshold and slope:

    1. Up to theta_max: from ``start_us`` up. While no step moved the knee (angle reached
       below ``response_deg``, the muscle's threshold is not crossed yet) the PW rises by
       ``coarse_step_us``. Once the knee moves, the next PW aims at theta_max +
       ``overshoot_deg`` along the measured angle-vs-PW slope (secant of the two highest
       steps); while only one step moved the knee, that secant runs through a step below the
       threshold and underestimates the slope, so it aims only half way. Every rise is kept
       within [``min_step_us``, ``max_step_us``] and never goes above ``pw_upper_us`` (the
       session's upper bound, at most the stimulator limit): a rise that would pass it tests
       the bound itself, and the search ends there if even the bound stays below theta_max.
       If the first step already exceeds
       theta_min, the search first steps down by ``coarse_step_us`` until a step stays below
       it (or PW 0 is reached).
    2. Refinement: for each target still not met within ``tolerance_deg``, widest bracket
       first, test the PW that interpolates linearly between the closest bracketing points
       (regula falsi), until the bracket is narrower than ``tolerance_us`` or the budget of
       ``max_steps`` steps runs out.
    3. Result: rho is interpolated between the bracketing points (the tested point itself when
       it reached the target within tolerance). A theta_max never reached gives rho_max =
       400 us and ``near_limit``.

    The clinic's automatic search (the bridge) and the in-silico study's rho tests
    (:func:`run_rho_tests`) are this one procedure with the same defaults; the clinic plans
    :func:`rho_search_plan_s` seconds for it.

    Use: ``while (pw := search.next_pw_us()) is not None: search.record(pw, reached)``, then
    ``search.result``.
    """

    condition: str
    start_us: float | None = None
    coarse_step_us: float = 60.0
    max_step_us: float = 60.0
    min_step_us: float = 10.0
    response_deg: float = 2.0
    overshoot_deg: float = 3.0
    max_steps: int = RHO_SEARCH_MAX_STEPS
    pw_upper_us: float = STIMULATOR_PW_LIMIT_US
    tolerance_deg: float = 1.0
    tolerance_us: float = 4.0
    theta_min_deg: float = THETA_MIN_DEG
    theta_max_deg: float | None = None
    points: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.condition = _check_condition(self.condition)
        if self.theta_max_deg is None:
            self.theta_max_deg = THETA_MAX_DEG[self.condition]
        if self.start_us is None:
            self.start_us = 90.0 if self.condition == "healthy" else 150.0
        if not 0 < self.theta_min_deg < self.theta_max_deg:
            raise ValueError("need 0 < theta_min_deg < theta_max_deg")
        if self.max_steps < 2:
            raise ValueError("max_steps must be at least 2")
        if not 0 < self.min_step_us <= self.max_step_us:
            raise ValueError("need 0 < min_step_us <= max_step_us")
        if not self.coarse_step_us > 0:
            raise ValueError("coarse_step_us must be positive")
        _check_pw("pw_upper_us", self.pw_upper_us)
        if self.pw_upper_us <= 0:
            raise ValueError("pw_upper_us must be positive")
        self.start_us = min(_check_pw("start_us", self.start_us), self.pw_upper_us)

    # -- the two targets as (lower bracket, upper bracket) of tested points
    def _bracket(self, target: float) -> tuple[tuple[float, float] | None,
                                               tuple[float, float] | None]:
        below = [p for p in self.points if p[1] < target]
        above = [p for p in self.points if p[1] >= target]
        lo = max(below, key=lambda p: p[0]) if below else None
        hi = min(above, key=lambda p: p[0]) if above else None
        return lo, hi

    def _met(self, target: float) -> bool:
        if any(abs(a - target) <= self.tolerance_deg for _, a in self.points):
            return True
        lo, hi = self._bracket(target)
        return lo is not None and hi is not None and hi[0] - lo[0] <= self.tolerance_us

    def _targets(self) -> tuple[float, float]:
        assert self.theta_max_deg is not None
        return self.theta_min_deg, self.theta_max_deg

    @property
    def done(self) -> bool:
        """True once both rho are found, theta_max is out of reach, or the budget is spent."""
        return self.next_pw_us() is None

    def _rise_us(self) -> float:
        """How far above the highest step the next one goes (us), from the measured slope."""
        _, theta_max = self._targets()
        p1, a1 = max(self.points)
        if a1 < self.response_deg:  # the knee does not move yet: threshold not crossed
            return self.coarse_step_us
        below = [p for p in self.points if p[0] < p1]
        p0, a0 = max(below) if below else (0.0, 0.0)  # PW 0 leaves the knee at rest
        a0 = max(a0, 0.0)
        if a1 <= a0:  # no slope measured (noise, fatigue): go up carefully
            return self.min_step_us
        rise = (theta_max + self.overshoot_deg - a1) * (p1 - p0) / (a1 - a0)
        if a0 < self.response_deg:  # the secant runs through a step below the threshold
            rise *= 0.5
        return min(self.max_step_us, max(self.min_step_us, rise))

    def next_pw_us(self) -> float | None:
        """PW of the next step test (us), or None when the search is over."""
        if len(self.points) >= self.max_steps:
            return None
        assert self.start_us is not None
        if not self.points:
            return float(self.start_us)
        theta_min, theta_max = self._targets()
        pws = [p for p, _ in self.points]
        if min(a for _, a in self.points) >= theta_min:  # even the weakest step went too far
            lowest = min(pws)
            return None if lowest <= 0 else float(max(0.0, lowest - self.coarse_step_us))
        if max(a for _, a in self.points) < theta_max - self.tolerance_deg:  # keep going up
            highest = max(pws)
            if highest >= self.pw_upper_us:  # theta_max is out of reach below the bound
                return None
            return float(min(self.pw_upper_us, round(highest + self._rise_us())))
        open_targets = []
        for target in (theta_min, theta_max):
            if not self._met(target):
                lo, hi = self._bracket(target)
                if lo is not None and hi is not None:
                    open_targets.append((hi[0] - lo[0], lo, hi, target))
        if not open_targets:
            return None
        _, lo, hi, target = max(open_targets)  # the widest bracket first
        pw = float(round(_interpolate(lo, hi, target)))
        return min(max(pw, lo[0] + 1.0), hi[0] - 1.0)  # strictly inside the bracket

    def record(self, pw_us: float, angle_deg_reached: float) -> None:
        """Store the angle reached by the step test at ``pw_us``."""
        if not (math.isfinite(pw_us) and math.isfinite(angle_deg_reached)):
            raise ValueError("pw_us and angle_deg_reached must be finite numbers")
        self.points.append((float(pw_us), float(angle_deg_reached)))

    def _rho(self, target: float) -> float | None:
        close = [p for p in self.points if abs(p[1] - target) <= self.tolerance_deg]
        if close:
            return min(close, key=lambda p: abs(p[1] - target))[0]
        lo, hi = self._bracket(target)
        if lo is None or hi is None:
            return None
        return _interpolate(lo, hi, target)

    @property
    def result(self) -> RhoResult:
        """The rho values found so far; raises ``RuntimeError`` if rho_min is not bracketed."""
        theta_min, theta_max = self._targets()
        rho_min = self._rho(theta_min)
        if rho_min is None:
            if self.points and min(a for _, a in self.points) >= theta_min:
                rho_min = min(p for p, _ in self.points)
            else:
                raise RuntimeError("the rho search has not bracketed theta_min yet")
        rho_max = self._rho(theta_max)
        if rho_max is None:
            rho_max = STIMULATOR_PW_LIMIT_US
        rho_max = max(rho_max, rho_min)
        return RhoResult(
            rho_min_us=float(round(rho_min)), rho_max_us=float(round(rho_max)),
            points=tuple(self.points),
            near_limit=rho_max >= NEAR_LIMIT_FRACTION * STIMULATOR_PW_LIMIT_US,
        )


def _interpolate(lo: tuple[float, float], hi: tuple[float, float], target: float) -> float:
    """PW where the line through two (pw, angle) points reaches ``target``."""
    (p0, a0), (p1, a1) = lo, hi
    if a1 <= a0:
        return 0.5 * (p0 + p1)
    return p0 + (target - a0) * (p1 - p0) / (a1 - a0)


def rho_search_plan_s(*, max_steps: int = RHO_SEARCH_MAX_STEPS,
                      rest_s: float = DEFAULT_REST_S, step_s: float = STEP_TEST_S) -> float:
    """Planned length of an automatic rho search (s): every step and the rests between them.

    Parameters
    ----------
    max_steps : step tests of the search (its budget).
    rest_s : rest after each step but the last (s).
    step_s : length of one step test (s).

    Returns
    -------
    ``max_steps * step_s + (max_steps - 1) * rest_s`` plus one second for late control ticks.
    """
    return max_steps * step_s + (max_steps - 1) * rest_s + 1.0


def run_rho_tests(knee: Plant, condition: str, *, rest_s: float = DEFAULT_REST_S,
                  seed: int = 0, search: RhoSearch | None = None,
                  ) -> tuple[RhoResult, list[Recording]]:
    """Run the rho_min / rho_max tests offline: RhoSearch steps with rest between them.

    Parameters
    ----------
    knee : the virtual patient (rested before the first step).
    condition : "healthy" or "sci".
    rest_s : rest after each step (s).
    seed : unused (the search is deterministic); kept so callers pass a session seed uniformly.
    search : a configured :class:`RhoSearch`; default one for ``condition``.

    Returns
    -------
    result, recordings : the rho values and the recording of every step test.
    """
    del seed
    search = RhoSearch(condition) if search is None else search
    recordings: list[Recording] = []
    while (pw := search.next_pw_us()) is not None:
        rec = execute(StepTest(pw), knee, name=f"rho_test_{len(recordings) + 1}_{pw:.0f}us")
        recordings.append(rec)
        search.record(pw, angle_reached_deg(rec))
        knee.rest(rest_s)
    return search.result, recordings
