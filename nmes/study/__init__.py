"""The in-silico study: the paper's experiment on a virtual cohort (issue 8, item 5).

Seven healthy subjects (H1-H4 five sessions, H5 three, H6-H7 two) and two with SCI (P1-P2, one
session) follow the paper's protocol on virtual knees: rho tests, identification, NARX model,
IGA tuning, controlled runs with the tuned gains and with the session's empirical gains. The
per-session pipeline is a plain function (:func:`simulate_session`), so other parts of the
project (e.g. the web demo seeding virtual patients' histories) can reuse it. See docs/study.md.
"""

from nmes.study.cohort import (
    EMPIRICAL_GAINS,
    REST_BETWEEN_RUNS_S,
    SubjectSpec,
    cohort,
    empirical_gains,
    subject_seed,
)
from nmes.study.output import tables_markdown, write_study
from nmes.study.runner import StudyResult, run_study
from nmes.study.session import (
    ROLES,
    CurrentOnlyComparison,
    RunOutcome,
    SessionOptions,
    SessionOutcome,
    SessionRecording,
    run_order,
    simulate_session,
    simulate_subject,
)
from nmes.study.tables import headline, session_summary

__all__ = [
    "EMPIRICAL_GAINS",
    "REST_BETWEEN_RUNS_S",
    "ROLES",
    "CurrentOnlyComparison",
    "RunOutcome",
    "SessionOptions",
    "SessionOutcome",
    "SessionRecording",
    "StudyResult",
    "SubjectSpec",
    "cohort",
    "empirical_gains",
    "headline",
    "run_order",
    "run_study",
    "session_summary",
    "simulate_session",
    "simulate_subject",
    "subject_seed",
    "tables_markdown",
    "write_study",
]
