"""Run plans from the backend, checked locally and turned into the core's run programs.

The plan JSON is documented in ``docs/device-api.md``. :meth:`RunPlan.from_json` refuses
(:class:`~bridge.safety.PlanRefusedError`) anything the bridge will not run: an unconfirmed plan,
an upper bound above the stimulator limit, a PW0 or identification range above the upper
bound, an unknown kind. :func:`build_program` returns the same program classes that the
offline simulator executes (``nmes.protocols``); only the sequencing of several rho steps with
real-time rest between them (:class:`RhoTestSequence`) lives here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.safety import PlanRefusedError, SafetyConfig, check_limits
from nmes.control import DEFAULT_TAU_S, STIMULATOR_PW_LIMIT_US, RiseController
from nmes.paper import THETA_MAX_DEG, THETA_MIN_DEG
from nmes.protocols import (
    CONTROL_TS_S,
    DEFAULT_REST_S,
    NEAR_LIMIT_FRACTION,
    OPEN_LOOP_TS_S,
    STEP_TEST_S,
    ControlledRun,
    IdentificationRun,
    RhoSearch,
    RunProgram,
    StepTest,
    angle_reached_deg,
)
from nmes.recordings import Recording

KINDS = ("rho_test", "identification", "controlled")


@dataclass(frozen=True)
class RunPlan:
    """One planned run, as handed out by ``GET /api/v1/device/runs/next``."""

    run_id: int
    kind: str
    condition: str
    duration_s: float
    pw_upper_us: float
    current_ma: float
    frequency_hz: float
    ts_s: float
    reference: str | None = None
    gains: dict[str, float] | None = None
    pw0_us: float | None = None
    tau_s: float = DEFAULT_TAU_S
    resting_angle_deg: float = 0.0
    seed: int | None = None
    rho_min_us: float | None = None
    rho_max_us: float | None = None
    mode: str | None = None
    pw_us: float | None = None
    theta_min_deg: float = THETA_MIN_DEG
    theta_max_deg: float | None = None
    rest_s: float = DEFAULT_REST_S
    max_chunk_samples: int = 4000
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_json(cls, data: dict[str, Any], config: SafetyConfig | None = None) -> RunPlan:
        """Parse and check a plan; raise :class:`PlanRefusedError` naming the problem."""
        config = config or SafetyConfig()
        if not isinstance(data, dict):
            raise PlanRefusedError("a plan must be a JSON object")
        if "confirmed" in data and data["confirmed"] is not True:
            raise PlanRefusedError("the plan is not confirmed by a clinician")
        kind = data.get("kind")
        if kind not in KINDS:
            raise PlanRefusedError(f"unknown run kind {kind!r}; expected one of {', '.join(KINDS)}")
        condition = data.get("condition")
        if condition not in THETA_MAX_DEG:
            raise PlanRefusedError(f"unknown condition {condition!r}")
        default_ts = CONTROL_TS_S if kind == "controlled" else OPEN_LOOP_TS_S
        values = {k: data[k] for k in _OPTIONAL if data.get(k) is not None}
        try:
            plan = cls(
                run_id=int(data["run_id"]), kind=kind, condition=condition,
                duration_s=float(data["duration_s"]), pw_upper_us=float(data["pw_upper_us"]),
                current_ma=float(data["current_ma"]), frequency_hz=float(data["frequency_hz"]),
                ts_s=float(data.get("ts_s") or default_ts), raw=dict(data), **values,
            )
        except KeyError as exc:
            raise PlanRefusedError(f"the plan lacks {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise PlanRefusedError(f"invalid plan: {exc}") from None
        plan.check(config)
        try:
            build_program(plan)  # the science core's own checks (gains, a too-short schedule, ...)
        except ValueError as exc:
            raise PlanRefusedError(f"invalid plan: {exc}") from None
        return plan

    def check(self, config: SafetyConfig) -> None:
        """Refuse unsafe or inconsistent plans (raises :class:`PlanRefusedError`)."""
        check_limits(config, pw_upper_us=self.pw_upper_us, current_ma=self.current_ma,
                     frequency_hz=self.frequency_hz, duration_s=self.duration_s)
        if not (math.isfinite(self.ts_s) and 0.001 <= self.ts_s <= 0.1):
            raise PlanRefusedError(f"ts_s={self.ts_s!r} outside [0.001, 0.1] s")
        if self.kind == "controlled":
            if self.reference not in ("sine", "step") or not self.gains:
                raise PlanRefusedError("a controlled run needs a reference (sine|step) and gains")
            self._below_upper("pw0_us", self.pw0_us)
        elif self.kind == "identification":
            self._below_upper("rho_min_us", self.rho_min_us)
            self._below_upper("rho_max_us", self.rho_max_us)
        elif self.mode == "single":
            self._below_upper("pw_us", self.pw_us)
        elif self.mode != "auto":
            raise PlanRefusedError(f"rho_test mode must be single or auto, got {self.mode!r}")

    def _below_upper(self, name: str, value: float | None) -> None:
        if value is None or not (math.isfinite(value) and 0 <= value <= self.pw_upper_us):
            raise PlanRefusedError(f"{name}={value!r} must be in [0, pw_upper_us="
                              f"{self.pw_upper_us:g}] us")


_OPTIONAL = ("reference", "gains", "pw0_us", "tau_s", "resting_angle_deg", "seed", "rho_min_us",
             "rho_max_us", "mode", "pw_us", "theta_min_deg", "theta_max_deg", "rest_s",
             "max_chunk_samples")


def build_program(plan: RunPlan) -> RunProgram:
    """The core's run program for ``plan`` (a :class:`RhoTestSequence` for rho tests)."""
    if plan.kind == "controlled":
        assert plan.gains is not None and plan.pw0_us is not None and plan.reference is not None
        g = plan.gains
        controller = RiseController(
            g["alpha1"], g["alpha2"], g["ks"], g["beta"], pw0_us=plan.pw0_us,
            pw_upper_us=plan.pw_upper_us, ts_s=plan.ts_s, tau_s=plan.tau_s)
        return ControlledRun(controller, plan.reference, plan.condition, plan.duration_s)
    if plan.kind == "identification":
        assert plan.rho_min_us is not None and plan.rho_max_us is not None
        return IdentificationRun(plan.rho_min_us, plan.rho_max_us, plan.condition,
                                 plan.seed or 0, duration_s=plan.duration_s, ts_s=plan.ts_s)
    theta_max = plan.theta_max_deg or THETA_MAX_DEG[plan.condition]
    search: RhoSearch | _SingleStep
    if plan.mode == "single":
        assert plan.pw_us is not None
        search = _SingleStep(plan.pw_us)
    else:
        search = RhoSearch(plan.condition, theta_min_deg=plan.theta_min_deg,
                           theta_max_deg=theta_max, pw_upper_us=plan.pw_upper_us)
    return RhoTestSequence(search, pw_upper_us=plan.pw_upper_us, rest_s=plan.rest_s,
                           ts_s=plan.ts_s, duration_s=plan.duration_s,
                           theta_max_deg=theta_max)


class _SingleStep:
    """A 'search' of exactly one step at a given PW (rho test mode ``single``)."""

    def __init__(self, pw_us: float) -> None:
        self.pw_us = pw_us
        self.points: list[tuple[float, float]] = []

    def next_pw_us(self) -> float | None:
        return None if self.points else self.pw_us

    def record(self, pw_us: float, angle_deg_reached: float) -> None:
        self.points.append((pw_us, angle_deg_reached))


class RhoTestSequence:
    """Rho step tests sample by sample: StepTest, rest (PW 0), next StepTest, ...

    The PW of each step comes from the search (:class:`~nmes.protocols.RhoSearch`, bounded by
    the plan's upper bound, or one fixed step); a step's angle reached is
    :func:`~nmes.protocols.angle_reached_deg` of its samples. A step above ``pw_upper_us`` is
    never tested (a guard: the search itself stops at the bound). Rest happens between steps,
    in the run's own (real) time.

    Attributes
    ----------
    done : the search is over (the run is complete).

    Each sample carries (:meth:`extras`) the step number (0 while resting), and while resting
    the seconds of rest left and the PW of the next step, so that the page can count the rest
    down and say what comes next, also after a reload.
    """

    kind = "rho_test"

    def __init__(self, search: RhoSearch | _SingleStep, *, pw_upper_us: float, rest_s: float,
                 ts_s: float, duration_s: float, theta_max_deg: float,
                 step_s: float = STEP_TEST_S) -> None:
        if not (math.isfinite(rest_s) and rest_s >= 0):
            raise ValueError(f"rest_s must be a finite number >= 0, got {rest_s!r}")
        self.search = search
        self.pw_upper_us = pw_upper_us
        self.rest_s = rest_s
        self.ts_s = ts_s
        self.duration_s = duration_s
        self.step_s = step_s
        self.theta_max_deg = theta_max_deg
        self.done = False
        self.capped = False
        self.step_index = 0
        self._sample_step = 0
        self._sample_rest_left_s = 0.0
        self._next_pw_us = 0.0
        self._step: StepTest | None = None
        self._phase_t0 = 0.0
        self._t: list[float] = []
        self._angle: list[float] = []

    def reference_deg(self, t_s: float) -> float:
        """No reference in open loop: 0.0."""
        return 0.0

    def tick(self, t_s: float, angle_deg: float) -> float:
        """PW for the sample at ``t_s``: the current step's, or 0 while resting or done."""
        self._sample_step = 0
        self._sample_rest_left_s = 0.0
        if self.done:
            return 0.0
        if self._step is not None:
            local = t_s - self._phase_t0
            self._t.append(local)
            self._angle.append(angle_deg)
            pw = self._step.tick(local, angle_deg)
            self._sample_step = self.step_index
            # by time, not by count: a late tick skips samples, the step still ends on time
            if local + self.ts_s >= self._step.duration_s - 1e-9:
                self._end_step(t_s + self.ts_s)  # the step's last sample: rest from the next
            return pw
        if self.step_index == 0 or t_s - self._phase_t0 >= self.rest_s - 1e-9:
            return self._start_step(t_s, angle_deg)
        self._sample_rest_left_s = self.rest_s - (t_s - self._phase_t0)
        return 0.0

    def _start_step(self, t_s: float, angle_deg: float) -> float:
        pw = self.search.next_pw_us()
        if pw is None or pw > self.pw_upper_us:
            self.capped = pw is not None
            self.done = True
            return 0.0
        self._step = StepTest(pw, duration_s=self.step_s, ts_s=self.ts_s)
        self.step_index += 1
        self._phase_t0 = t_s
        self._t, self._angle = [], []
        return self.tick(t_s, angle_deg)

    def time_is_up(self, t_s: float) -> None:
        """The planned time ran out at ``t_s``: a step that lasted its whole length still
        counts, even when late ticks skipped its last samples."""
        if self._step is not None and t_s - self._phase_t0 >= self._step.duration_s - 1e-9:
            self._end_step(t_s)

    def _end_step(self, rest_from_s: float) -> None:
        assert self._step is not None
        rec = Recording(t_s=np.array(self._t), ref_deg=np.zeros(len(self._t)),
                        angle_deg=np.array(self._angle), pw_us=np.full(len(self._t),
                                                                       self._step.pw_us))
        self.search.record(self._step.pw_us, angle_reached_deg(rec))
        self._step = None
        self._phase_t0 = rest_from_s
        nxt = self.search.next_pw_us()
        if nxt is None or nxt > self.pw_upper_us:  # no useless rest before the end
            self.capped = nxt is not None
            self.done = True
        self._next_pw_us = 0.0 if self.done or nxt is None else nxt

    def extras(self) -> dict[str, float]:
        """Extra columns of the current sample: ``step`` = step number (0 while resting),
        ``rest_left_s`` = rest left (s, 0 outside a rest), ``next_pw_us`` = PW of the next
        step (0 outside a rest)."""
        resting = self._sample_rest_left_s > 0.0
        return {"step": float(self._sample_step),
                "rest_left_s": round(self._sample_rest_left_s, 3),
                "next_pw_us": self._next_pw_us if resting else 0.0}

    def result(self) -> dict[str, Any]:
        """The ``rho_result`` of the finish report (rho values null when not found)."""
        points = list(self.search.points)
        rho_min: float | None = None
        rho_max: float | None = None
        advise = False
        if isinstance(self.search, RhoSearch) and points:
            try:
                res = self.search.result
            except RuntimeError:
                res = None
            if res is not None:
                rho_min = res.rho_min_us
                tol = self.search.tolerance_deg
                reached = any(a >= self.theta_max_deg - tol for _, a in points)
                rho_max = res.rho_max_us if reached else None
                # unreached theta_max: advise only if the steps got near the stimulator limit
                # (a search cut short, or capped by a comfort bound, says nothing about it)
                advise = res.near_limit if reached else (
                    max(p for p, _ in points) >= NEAR_LIMIT_FRACTION * STIMULATOR_PW_LIMIT_US)
        return {"rho_min_us": rho_min, "rho_max_us": rho_max,
                "steps": [{"pw_us": p, "angle_deg": a} for p, a in points],
                "advise_raise_current": bool(advise)}
