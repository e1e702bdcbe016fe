"""Pydantic 2 request and response bodies of the JSON API."""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Literal
from zoneinfo import available_timezones

from fastapi import Path
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    computed_field,
    model_validator,
)

from backend.models import DEFAULT_TIMEZONE
from backend.services.recording_store import MAX_CHUNK_SAMPLES, MAX_CHUNKS
from backend.services.run_text import stall_text, timing_flag
from nmes.control import STIMULATOR_PW_LIMIT_US

MAX_ID = 2_147_483_647


def _no_nul(value: str) -> str:
    if "\x00" in value:
        raise ValueError("text must not contain NUL characters")
    return value


def _number(value: object) -> object:
    # pydantic's lax mode takes true as 1 and "80" as 80: a body must say numbers as numbers
    if isinstance(value, bool | str):
        raise ValueError("must be a JSON number (not a string or a boolean)")
    return value


def _date(value: object) -> object:
    # lax mode reads 0 as 1970-01-01 (a Unix time): a date is an ISO string "YYYY-MM-DD"
    if isinstance(value, dt.date):
        return value
    if not isinstance(value, str) or not re.fullmatch(r"\d{4}-\d{2}-\d{2}", value):
        raise ValueError("must be a date as a string YYYY-MM-DD")
    return value


NUMBER = BeforeValidator(_number)
IsoDate = Annotated[dt.date, BeforeValidator(_date)]
"""A date given as ``YYYY-MM-DD`` (no number, no date-time)."""
Text = Annotated[str, AfterValidator(_no_nul)]
Name = Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]
Finite = Annotated[float, NUMBER, Field(allow_inf_nan=False)]
PwUs = Annotated[float, NUMBER, Field(gt=0, le=STIMULATOR_PW_LIMIT_US, allow_inf_nan=False)]
IdField = Annotated[int, NUMBER, Field(ge=1, le=MAX_ID)]
PathId = Annotated[int, Path(ge=1, le=MAX_ID)]
Condition = Literal["healthy", "sci"]
Reference = Literal["sine", "step"]


class Orm(BaseModel):
    """Base for responses read from ORM objects."""

    model_config = ConfigDict(from_attributes=True)


class Message(BaseModel):
    """An error or a plain acknowledgement."""

    detail: str


class ErrorItem(BaseModel):
    """One problem of a request that failed validation."""

    loc: list[str | int]
    msg: str
    type: str


class Problem(BaseModel):
    """A 422 answer: ``detail`` says what is wrong; ``errors`` lists each field's problem."""

    detail: str
    errors: list[ErrorItem] | None = None


class LoginIn(BaseModel):
    """Credentials."""

    username: Annotated[str, Field(min_length=1, max_length=100), AfterValidator(_no_nul)]
    password: Annotated[str, Field(min_length=1, max_length=200), AfterValidator(_no_nul)]


RestS = Annotated[float, NUMBER, Field(ge=0, le=3600, allow_inf_nan=False)]
"""The clinic's rest between runs (s): 0 (none) to one hour."""


def _known_timezone(value: str) -> str:
    if value not in available_timezones():
        raise ValueError(f"unknown time zone {value!r} (an IANA name such as Europe/Zurich)")
    return value


TimeZoneName = Annotated[str, Field(min_length=1, max_length=64),
                         AfterValidator(_known_timezone)]
"""An IANA time zone name (``Europe/Zurich``, ``UTC``)."""


class ClinicIn(BaseModel):
    """A new clinic (its rest between runs defaults to ``NMES_REST_BETWEEN_RUNS_S``)."""

    name: Name
    timezone: TimeZoneName = DEFAULT_TIMEZONE
    rest_between_runs_s: RestS | None = None


class ClinicPatch(BaseModel):
    """What an admin changes of a clinic (at least one field)."""

    model_config = ConfigDict(extra="forbid")

    timezone: TimeZoneName | None = None
    rest_between_runs_s: RestS | None = None

    @model_validator(mode="after")
    def _something(self) -> ClinicPatch:
        if self.timezone is None and self.rest_between_runs_s is None:
            raise ValueError("give timezone or rest_between_runs_s")
        return self


class ClinicOut(Orm):
    """A clinic."""

    id: int
    name: str
    rest_between_runs_s: float
    timezone: str
    created_at: dt.datetime


class UserIn(BaseModel):
    """A new user."""

    username: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.@-]{1,100}$")]
    password: Annotated[str, Field(min_length=8, max_length=200), AfterValidator(_no_nul)]
    role: Literal["platform_admin", "admin", "clinician"]
    clinic_id: IdField
    full_name: Annotated[str, Field(max_length=200), AfterValidator(_no_nul)] = ""


class UserPatch(BaseModel):
    """Changes to a user."""

    password: Annotated[str, Field(min_length=8, max_length=200),
                        AfterValidator(_no_nul)] | None = None
    role: Literal["platform_admin", "admin", "clinician"] | None = None
    is_active: bool | None = None
    full_name: Annotated[str, Field(max_length=200), AfterValidator(_no_nul)] | None = None


class UserOut(Orm):
    """A user (never the password hash)."""

    id: int
    username: str
    role: str
    clinic_id: int
    full_name: str
    is_active: bool
    created_at: dt.datetime


class LoginOut(BaseModel):
    """A new browser session; the CSRF token is also in the ``nmes_csrf`` cookie."""

    user: UserOut
    csrf_token: str
    expires_at: dt.datetime


class DeviceIn(BaseModel):
    """A new device bridge."""

    name: Name
    clinic_id: IdField


class DeviceOut(Orm):
    """A device bridge."""

    id: int
    name: str
    clinic_id: int
    revoked_at: dt.datetime | None
    last_seen_at: dt.datetime | None
    created_at: dt.datetime


class DeviceWithToken(DeviceOut):
    """A device with its API token: shown once, stored hashed."""

    token: str


class MeOut(BaseModel):
    """Who is calling."""

    kind: Literal["user", "device"]
    user: UserOut | None
    device: DeviceOut | None


class PatientBase(BaseModel):
    """Clinical description of a patient (pseudonymous)."""

    birth_year: Annotated[int, NUMBER, Field(ge=1900, le=2100)] | None = None
    sex: Literal["female", "male", "other"] | None = None
    injury_level: Annotated[str, Field(max_length=20), AfterValidator(_no_nul)] | None = None
    injury_date: IsoDate | None = None
    ais_grade: Literal["A", "B", "C", "D", "E"] | None = None
    notes: Annotated[str, Field(max_length=5000), AfterValidator(_no_nul)] = ""


class PatientIn(PatientBase):
    """A new patient; ``clinic_id`` is the caller's clinic unless an admin names one."""

    code: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,40}$")]
    condition: Condition
    clinic_id: IdField | None = None


def _drop_default(schema: dict[str, Any]) -> None:
    schema.pop("default", None)


def _omittable() -> Any:
    """A PATCH field that may be left out (then unchanged) but is never null: its default is
    not validated and not in the schema."""
    return Field(default=None, json_schema_extra=_drop_default)


class PatientPatch(BaseModel):
    """Changes to a patient; only the fields given are changed.

    ``code``, ``condition`` and ``notes`` may be omitted but not null (the stored patient always
    has them); the clinical details may be null (cleared).
    """

    code: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,40}$")] = _omittable()
    condition: Condition = _omittable()
    birth_year: Annotated[int, NUMBER, Field(ge=1900, le=2100)] | None = None
    sex: Literal["female", "male", "other"] | None = None
    injury_level: Annotated[str, Field(max_length=20), AfterValidator(_no_nul)] | None = None
    injury_date: IsoDate | None = None
    ais_grade: Literal["A", "B", "C", "D", "E"] | None = None
    notes: Annotated[str, Field(max_length=5000), AfterValidator(_no_nul)] = _omittable()


class PatientOut(Orm):
    """A patient."""

    id: int
    clinic_id: int
    code: str
    condition: str
    birth_year: int | None
    sex: str | None
    injury_level: str | None
    injury_date: dt.date | None
    ais_grade: str | None
    notes: str
    created_at: dt.datetime
    updated_at: dt.datetime


class PatientPage(BaseModel):
    """A page of a patient search."""

    items: list[PatientOut]
    total: int


class SessionCreate(BaseModel):
    """Open a session."""

    session_date: IsoDate | None = None


class FeedbackIn(BaseModel):
    """The patient's comfort rating and the clinician's notes (of a run or a session)."""

    model_config = ConfigDict(extra="forbid")

    comfort_0_10: Annotated[int | None, Field(ge=0, le=10)] = None
    clinician_notes: Annotated[str, Field(max_length=2000), AfterValidator(_no_nul)] | None = None


class SetupDefaults(BaseModel):
    """What the setup form offers: the last set-up session's settings (``from_session``), else
    the SPEC defaults."""

    frequency_hz: float
    current_ma: float
    electrode: str
    resting_angle_deg: float = 0.0
    device_id: int | None = None
    from_session: int | None = None
    previous_motor_point: dict[str, Any] | None
    needs_identification: bool


class SessionOut(Orm):
    """A session and the step it is at."""

    id: int
    patient_id: int
    number: int
    state: str
    next_action: str
    clinician_id: int | None
    device_id: int | None
    session_date: dt.date
    frequency_hz: float | None
    current_ma: float | None
    electrode: str | None
    resting_angle_deg: float | None
    motor_point: dict[str, Any] | None
    rho_min_us: float | None
    rho_max_us: float | None
    pw_upper_us: float | None
    comfort_0_10: int | None = None
    clinician_notes: str | None = None
    created_at: dt.datetime
    closed_at: dt.datetime | None


class SessionGuide(BaseModel):
    """What the wizard's pages show beside the session's own fields, for any client."""

    empirical_set: dict[str, Any] = Field(
        description="The session's empirical gain set: number (1-5, the paper's rule) and gains")
    rho_suggestion: dict[str, float | None] = Field(
        description="rho_min_us / rho_max_us from the session's rho tests (the automatic "
        "search's result, else interpolated) and the default pw_upper_us for that rho_max")
    rest: dict[str, Any] = Field(
        description="The clinic's rest between runs: rest_s, rest_left_s (0 when rested) and "
        "last_run_id (the run that stimulated last)")


class SessionDetail(SessionOut):
    """A session with the setup defaults and what its pages show."""

    defaults: SetupDefaults
    guide: SessionGuide


class SetupIn(BaseModel):
    """Step 1: stimulation settings and the device."""

    frequency_hz: Annotated[float, NUMBER, Field(gt=0, le=100, allow_inf_nan=False)] = 25.0
    current_ma: Annotated[float, NUMBER, Field(gt=0, le=200, allow_inf_nan=False)]
    electrode: Annotated[str, Field(min_length=1, max_length=100), AfterValidator(_no_nul)] = \
        "50x90 mm"
    resting_angle_deg: Annotated[float, NUMBER, Field(ge=-90, le=180, allow_inf_nan=False)]
    device_id: IdField


class MotorPointIn(BaseModel):
    """Step 2: where the electrodes go (the skin spot with the lowest motor threshold)."""

    description: Annotated[str, Field(min_length=1, max_length=500), AfterValidator(_no_nul)]
    x_mm: Annotated[float, NUMBER, Field(ge=-1000, le=1000, allow_inf_nan=False)] | None = None
    y_mm: Annotated[float, NUMBER, Field(ge=-1000, le=1000, allow_inf_nan=False)] | None = None
    threshold_ma: Annotated[float, NUMBER, Field(ge=0, le=200, allow_inf_nan=False)] | None = None


class RhoIn(BaseModel):
    """Step 3: rho_min, rho_max and the upper bound (default rho_max)."""

    rho_min_us: PwUs
    rho_max_us: PwUs
    pw_upper_us: PwUs | None = None


class RhoOut(BaseModel):
    """The session after the rho step, with an advice when rho_max is near the limit."""

    session: SessionOut
    advice: str | None


class TuningCompleteIn(BaseModel):
    """End of the tuning step."""

    allow_without_tuned_gains: bool = False


class CloseIn(BaseModel):
    """Close a session (``abandon`` closes it from any step)."""

    abandon: bool = False


class Gains(BaseModel):
    """RISE gains, all finite and > 0."""

    alpha1: Annotated[float, NUMBER, Field(gt=0, le=1e6, allow_inf_nan=False)]
    alpha2: Annotated[float, NUMBER, Field(gt=0, le=1e6, allow_inf_nan=False)]
    ks: Annotated[float, NUMBER, Field(gt=0, le=1e6, allow_inf_nan=False)]
    beta: Annotated[float, NUMBER, Field(gt=0, le=1e6, allow_inf_nan=False)]


class RunPlanIn(BaseModel):
    """Plan a run; which fields apply depends on ``kind`` (see the services)."""

    kind: Literal["rho_test", "identification", "controlled"]
    mode: Literal["single", "auto"] | None = None
    pw_us: PwUs | None = None
    pw_upper_us: PwUs | None = None
    seed: Annotated[int, NUMBER, Field(ge=0, le=MAX_ID)] | None = None
    duration_s: Annotated[float, NUMBER, Field(gt=0, le=600, allow_inf_nan=False)] | None = None
    reference: Reference | None = None
    gains_source: Literal["tuned", "empirical"] | None = None
    gains: Gains | None = None
    tuning_result_id: IdField | None = None
    tau_s: Annotated[float, NUMBER, Field(ge=0, le=1, allow_inf_nan=False)] | None = None
    rest_override_reason: Annotated[str, Field(min_length=1, max_length=500),
                                    AfterValidator(_no_nul)] | None = Field(
        None, description="Why this identification or controlled run starts before the "
        "clinic's rest since the last run has passed (audited); without it such a run is "
        "refused with 409 and rest_left_s")


class RunOut(Orm):
    """A run: plan, status and summary."""

    id: int
    patient_id: int
    session_id: int | None
    device_id: int | None
    kind: str
    role: str | None
    reference: str | None
    alpha1: float | None
    alpha2: float | None
    ks: float | None
    beta: float | None
    gains_source: str | None
    tuning_result_id: int | None
    pw0_us: float | None
    pw_upper_us: float
    duration_s: float
    current_ma: float | None
    frequency_hz: float | None
    ts_s: float
    tau_s: float | None
    seed: int | None
    rho_min_us: float | None
    rho_max_us: float | None
    mode: str | None
    pw_us: float | None
    status: str
    stop_cause: str | None
    stop_t_s: float | None
    complete: bool
    comfort_0_10: int | None
    clinician_notes: str | None
    stop_requested_at: dt.datetime | None
    timing: dict[str, Any] | None
    rho_result: dict[str, Any] | None
    metrics: dict[str, Any] | None
    columns: list[str] | None
    n_chunks: int
    n_samples: int
    source_name: str | None
    created_at: dt.datetime
    confirmed_at: dt.datetime | None
    claimed_at: dt.datetime | None
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    finished_at: dt.datetime | None
    voided_at: dt.datetime | None = None
    void_reason: str | None = None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def stop_detail(self) -> str | None:
        """A ``deadline_missed`` stop's account in words: how long the PW was held and where
        the time went (from the bridge's ``timing.stall``)."""
        return stall_text(self.timing) if self.stop_cause == "deadline_missed" else None

    @computed_field  # type: ignore[prop-decorator]
    @property
    def timing_flag(self) -> dict[str, Any] | None:
        """Set when the bridge missed more than 0.1 % of the run's ticks: the count, the
        share and the account in words (:func:`backend.services.run_text.timing_flag`)."""
        return timing_flag(self.timing, self.n_samples)


class VoidIn(BaseModel):
    """Why a run is voided (kept, but out of training and the tables)."""

    reason: Annotated[str, Field(min_length=1, max_length=500), AfterValidator(_no_nul)]


class SamplesOut(BaseModel):
    """Columnar samples of a run (``columns`` maps a column name to its values)."""

    run_id: int
    n_samples: int
    n_points: int
    columns: dict[str, list[float]]


class MetricsOut(BaseModel):
    """Metrics of a finished run (null until it is finished)."""

    run_id: int
    status: str
    metrics: dict[str, Any] | None


class HeartbeatIn(BaseModel):
    """A bridge's heartbeat."""

    bridge_version: Annotated[str, Field(max_length=50), AfterValidator(_no_nul)] | None = None
    state: Literal["idle", "running", "error"] | None = None
    run_id: IdField | None = None


class HeartbeatOut(BaseModel):
    """The backend's answer to a heartbeat."""

    device_id: int
    server_time: dt.datetime
    confirmed_runs: int


class PlanOut(BaseModel):
    """The plan a bridge executes (docs/device-api.md)."""

    run_id: int
    session_id: int | None
    status: str
    condition: Condition
    kind: str
    reference: str | None
    gains: Gains | None
    gains_source: str | None
    pw0_us: float | None
    pw_upper_us: float
    duration_s: float
    current_ma: float | None
    frequency_hz: float | None
    ts_s: float
    tau_s: float | None
    resting_angle_deg: float | None
    seed: int | None
    rho_min_us: float | None
    rho_max_us: float | None
    mode: str | None
    pw_us: float | None
    theta_min_deg: float
    theta_max_deg: float
    max_chunk_samples: int


class StartedIn(BaseModel):
    """The bridge started a run."""

    started_at: dt.datetime | None = None


# strict: a JSON number only (integers too), never a string, a boolean or null coerced into a
# sample. pydantic's strict float refuses those itself, in its compiled core; a NUMBER validator
# here would be a Python call per sample (400 a 100-sample chunk)
Sample = Annotated[float, Field(strict=True, allow_inf_nan=False)]
ChunkColumn = Annotated[list[Sample], Field(min_length=1, max_length=MAX_CHUNK_SAMPLES)]


class ChunkIn(BaseModel):
    """Samples of one chunk of a run, by column."""

    t_s: ChunkColumn
    ref_deg: ChunkColumn
    angle_deg: ChunkColumn
    pw_us: ChunkColumn
    extra: Annotated[dict[str, ChunkColumn], Field(max_length=8)] = Field(default_factory=dict)


class ChunkOut(BaseModel):
    """Whether a chunk was stored (201) or was an identical duplicate (200)."""

    run_id: int
    seq: int
    n_samples: int
    stored: bool


StallMs = Annotated[float, NUMBER, Field(ge=0, le=3_600_000, allow_inf_nan=False)]


class Stall(BaseModel):
    """Where the time went when the bridge's hold rule stopped a run (``deadline_missed``).

    The phases (ms) follow each other from the last PW command to the check that found it
    held too long (docs/device-api.md, ``finish``).
    """

    held_ms: StallMs
    limit_ms: StallMs
    wake_late_ms: StallMs
    sink_ms: StallMs
    hook_ms: StallMs
    bookkeeping_ms: StallMs
    sleep_ms: StallMs
    wake_up_ms: StallMs
    reference_ms: StallMs
    read_ms: StallMs
    reading_age_ms: StallMs
    phase: Literal["sink", "hook", "bookkeeping", "sleep", "wake_up", "reference", "read",
                   "reading_age"]
    window_ms: StallMs | None = None
    """The window around the stall in which the kernel's counters below were taken."""
    steal_ms: StallMs | None = None
    """The machine's steal time (all virtual CPUs): the hypervisor ran something else."""
    run_queue_wait_ms: StallMs | None = None
    cpu_ms: StallMs | None = None
    major_faults: Annotated[int, NUMBER, Field(ge=0, le=MAX_ID)] | None = None
    involuntary_switches: Annotated[int, NUMBER, Field(ge=0, le=MAX_ID)] | None = None


class Timing(BaseModel):
    """Real-time statistics of the bridge's loop."""

    tick_p50_ms: Annotated[float, NUMBER, Field(ge=0, allow_inf_nan=False)] | None = None
    tick_p99_ms: Annotated[float, NUMBER, Field(ge=0, allow_inf_nan=False)] | None = None
    jitter_ms: Annotated[float, NUMBER, Field(ge=0, allow_inf_nan=False)] | None = None
    missed_deadlines: Annotated[int, NUMBER, Field(ge=0, le=MAX_ID)] = 0
    stall: Stall | None = None
    """A ``deadline_missed`` stop's account of the held PW (None for other ends)."""


class RhoStep(BaseModel):
    """One open-loop step of a rho test."""

    pw_us: Annotated[float, NUMBER, Field(ge=0, le=STIMULATOR_PW_LIMIT_US, allow_inf_nan=False)]
    angle_deg: Finite


class RhoResultIn(BaseModel):
    """Outcome of a rho test."""

    rho_min_us: PwUs | None = None
    rho_max_us: PwUs | None = None
    steps: Annotated[list[RhoStep], Field(max_length=200)] = Field(default_factory=list)
    advise_raise_current: bool = False


StopCause = Literal["patient_button", "browser_stop", "angle_missing", "angle_frozen",
                    "angle_out_of_range", "deadline_missed", "link_lost", "tracking_lost",
                    "duration_limit", "bridge_error", "electrode_error", "stimulator_lost",
                    "stop_unconfirmed", "bridge_restart", "bridge_shutdown", "plan_refused"]


class FinishIn(BaseModel):
    """The bridge's final report of a run."""

    status: Literal["completed", "stopped"]
    stop_cause: StopCause | None = None
    stop_t_s: Annotated[float, NUMBER, Field(ge=0, le=3600, allow_inf_nan=False)] | None = None
    n_chunks: Annotated[int, NUMBER, Field(ge=0, le=MAX_CHUNKS)]
    n_samples: Annotated[int, NUMBER, Field(ge=0, le=100_000_000)]
    timing: Timing | None = None
    rho_result: RhoResultIn | None = None
    delivered_frequency_hz: Annotated[float, NUMBER, Field(gt=0, le=1000,
                                                          allow_inf_nan=False)] | None = None
    """The frequency the stimulator delivered (the plan's on its period grid: a RehaStim2
    delivers 33 Hz as 32.8 Hz), kept in the stored report; None when the adapter does not
    say."""


class FinishOut(BaseModel):
    """State of a run after its finish report."""

    run_id: int
    status: str
    missing_chunks: list[int]


class CommandOut(BaseModel):
    """What the bridge must do: stop, or carry on."""

    stop: bool
    cause: str | None
    requested_at: dt.datetime | None


class ModelOut(Orm):
    """A model version of a patient (weights downloadable apart)."""

    id: int
    patient_id: int
    version: int
    architecture: str
    ts_s: float | None
    metrics: dict[str, Any]
    weights_sha256: str
    weights_bytes: int
    job_id: int | None
    notes: str
    created_at: dt.datetime
    run_ids: list[int]


class CandidateIn(BaseModel):
    """One ranked gain set of the tuner."""

    gains: Gains
    cost: Finite | None = None
    tracks: bool | None = None
    """Whether the simulated knee reached the reference's tracking band (None: not said)."""
    response: dict[str, Any] | None = None


class TuningIn(BaseModel):
    """A tuning result (the workers write these; the API lets an offline tuner do it too)."""

    reference: Reference
    candidates: Annotated[list[CandidateIn], Field(min_length=1, max_length=200)]
    settings: dict[str, Any] = Field(default_factory=dict)
    model_version_id: IdField | None = None


class TuningOut(Orm):
    """A tuning result with its ranked candidates and the chosen gains."""

    id: int
    patient_id: int
    session_id: int | None
    model_version_id: int | None
    reference: str
    settings: dict[str, Any]
    candidates: list[dict[str, Any]]
    chosen_index: int | None
    chosen_gains: dict[str, Any] | None
    chosen_by_id: int | None
    chosen_at: dt.datetime | None
    job_id: int | None
    created_at: dt.datetime
    recommendation: dict[str, Any] | None = Field(
        None, description="What the tuning page preselects and why: index, kind (chosen, "
        "model, incumbent, fallback, proposal), reason, empirical_set, gains, tuned_for "
        "({pw0_us, pw_upper_us}), stale (tuned for another PW0 or bound than the session's)")


class ChooseIn(BaseModel):
    """The candidate the clinician picks (index in the ranking, 0 = best)."""

    candidate_index: Annotated[int, NUMBER, Field(ge=0, le=1000)]


class JobParams(BaseModel):
    """What a clinician may say about a job; the workers complete the rest.

    Network sizes and IGA settings are not open to requests (a worker's resources are the
    clinic's): the configuration and the IGA preset are chosen by name.
    """

    model_config = ConfigDict(extra="forbid")
    run_ids: Annotated[list[IdField], Field(min_length=1, max_length=1000)] | None = None
    seed: Annotated[int, NUMBER, Field(ge=0, le=2**31 - 1)] | None = None
    config: Literal["paper", "default"] | None = None
    references: Annotated[list[Literal["sine", "step"]], Field(min_length=1,
                                                                max_length=2)] | None = None
    reference: Literal["sine", "step"] | None = None
    preset: Literal["first-session", "later-session"] | None = None
    model_version_id: IdField | None = None
    target: Literal["current", "next"] | None = None


class JobIn(BaseModel):
    """Queue a background job for a patient."""

    kind: Literal["train_model", "tune_gains", "prepare_next_session"]
    session_id: IdField | None = None
    params: JobParams = Field(default_factory=JobParams)


class JobOut(Orm):
    """A background job."""

    id: int
    kind: str
    state: str
    progress: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    params: dict[str, Any]
    requested_by_id: int | None
    patient_id: int | None
    session_id: int | None
    celery_task_id: str | None
    cancel_requested: bool
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


class AuditVerifyOut(BaseModel):
    """Result of the audit chain check."""

    ok: bool
    n_entries: int
    first_broken_id: int | None
    reason: str | None
    n_checkpoints: int = 0
    """Signed checkpoints read from the anchor file (outside the database)."""


class AuditEntryOut(Orm):
    """One audit entry."""

    id: int
    at: dt.datetime
    actor_kind: str
    actor_id: int | None
    actor_name: str
    action: str
    resource: str
    resource_id: str
    patient_id: int | None
    ip: str
    detail: dict[str, Any]
    hash: str


class ImportIn(BaseModel):
    """A past recording (CSV of SPEC section 9) to import as training data."""

    csv: Annotated[str, Field(min_length=1, max_length=20_000_000), AfterValidator(_no_nul)]
    name: Annotated[str, Field(max_length=200), AfterValidator(_no_nul)] = ""
    role: Literal["tuned", "empirical", "identification"]
    reference: Reference | None = None
    session_id: IdField | None = None


class HealthOut(BaseModel):
    """Liveness."""

    status: str


class ReadyOut(BaseModel):
    """Readiness: database and broker."""

    status: str
    database: str
    broker: str
