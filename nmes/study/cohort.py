"""The virtual cohort of the in-silico study and the paper's fixed protocol constants.

The paper (Arcolezi et al. 2021, section 4) studied seven healthy volunteers and two people
with SCI: H1-H4 came to five sessions, H5 to three, H6-H7 to two, P1-P2 to one. Every session
compared the IGA-tuned gains with one empirical gain set, a different one per session.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nmes import paper
from nmes.control import RiseGains
from nmes.references import Condition

EMPIRICAL_GAINS: tuple[RiseGains, ...] = tuple(RiseGains(*g) for g in paper.EMPIRICAL_GAINS)
"""``nmes.paper.EMPIRICAL_GAINS`` (sessions 1 to 5) as :class:`RiseGains`."""

REST_BETWEEN_RUNS_S = paper.REST_BETWEEN_RUNS_S

MIN_DAYS_BETWEEN_SESSIONS = 2
MAX_DAYS_BETWEEN_SESSIONS = 5
"""Days between two sessions: at least 48 h as in the paper, drawn uniformly in [2, 5]."""


@dataclass(frozen=True)
class SubjectSpec:
    """One virtual participant: a name as in the paper, a condition and a number of sessions.

    ``seed`` is the individual: ``VirtualKnee.from_preset(condition, seed)`` is this subject.
    """

    name: str
    condition: str
    sessions: int
    seed: int

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("a subject needs a name")
        try:
            Condition(self.condition)
        except ValueError:
            raise ValueError(f"subject {self.name}: unknown condition {self.condition!r}; "
                             f"expected healthy or sci") from None
        if self.sessions < 1:
            raise ValueError(f"subject {self.name}: sessions must be at least 1, "
                             f"got {self.sessions}")


PAPER_SESSIONS: tuple[tuple[str, str, int], ...] = (
    ("H1", "healthy", 5), ("H2", "healthy", 5), ("H3", "healthy", 5), ("H4", "healthy", 5),
    ("H5", "healthy", 3), ("H6", "healthy", 2), ("H7", "healthy", 2),
    ("P1", "sci", 1), ("P2", "sci", 1),
)
"""(name, condition, sessions) of the paper's participants, in the order of its tables."""

DESIGN_SEEDS: tuple[int, ...] = (0, 1)
"""Study seeds the method's choices may be made on (``nmes study --cohort design``): the trust
radius, k = 0, the population set (:data:`nmes.study.yardstick.POPULATION_SET`) were chosen
on them. Fixed before any evaluation figure was taken (issue 25)."""

EVALUATION_SEEDS: tuple[int, ...] = tuple(range(2, 10))
"""Study seeds kept for evaluation only (``nmes study --cohort evaluation``): no choice of the
method may look at them; the headline the docs report is theirs, both plant families."""

COHORTS: dict[str, tuple[int, ...]] = {"design": DESIGN_SEEDS, "evaluation": EVALUATION_SEEDS}
"""The named cohorts of ``nmes study --cohort``."""

QUICK_SESSIONS: tuple[tuple[str, str, int], ...] = (("H1", "healthy", 2), ("P1", "sci", 1))
"""The ``--quick`` cohort: H1 with two sessions (first and later-session pipeline) and P1."""


def subject_seed(study_seed: int, name: str) -> int:
    """Seed of the virtual individual ``name`` in the study seeded ``study_seed``.

    ``100 * study_seed + k`` with k the subject's position in :data:`PAPER_SESSIONS` (H1 = 1,
    P2 = 9), so H1 of study seed 0 is ``VirtualKnee.from_preset("healthy", 1)`` whatever cohort
    (full or quick) it is part of.
    """
    names = [n for n, _, _ in PAPER_SESSIONS]
    if name not in names:
        raise ValueError(f"unknown subject {name!r}; known: {', '.join(names)}")
    if study_seed < 0:
        raise ValueError(f"the study seed must be >= 0, got {study_seed}")
    return 100 * int(study_seed) + names.index(name) + 1


def cohort(study_seed: int = 0, *, quick: bool = False,
           sessions: int | None = None) -> list[SubjectSpec]:
    """The paper's cohort (or the quick one) with each subject's individual seed.

    ``sessions`` gives every subject that many sessions instead of the paper's (``nmes study
    --sessions N``: longer therapies than the paper's; the same individuals).
    """
    if sessions is not None and sessions < 1:
        raise ValueError(f"sessions must be at least 1, got {sessions}")
    table = QUICK_SESSIONS if quick else PAPER_SESSIONS
    return [SubjectSpec(name, condition, n if sessions is None else sessions,
                        subject_seed(study_seed, name))
            for name, condition, n in table]


def empirical_gains(session_index: int) -> RiseGains:
    """The empirical gain set of a session (0-based): ``nmes.paper.empirical_gains``'s rule."""
    if session_index < 0:
        raise ValueError(f"session_index must be >= 0, got {session_index}")
    return RiseGains(*paper.empirical_gains(session_index + 1))


def session_seeds(subject_seed_value: int, session_index: int) -> dict[str, int]:
    """Independent seeds of one session: identification schedule, the session pipeline (its
    training and tuning seeds derive from it, :func:`nmes.pipeline.pipeline_seeds`), and the
    plant-oracle diagnostic."""
    state = np.random.SeedSequence([int(subject_seed_value), 7, int(session_index)])
    ident, pipeline, oracle = (int(s) for s in state.generate_state(3) % (2**31 - 1))
    return {"identification": ident, "pipeline": pipeline, "oracle": oracle}


def days_between_sessions(subject_seed_value: int, n_sessions: int) -> list[int]:
    """Days before each later session (n_sessions - 1 values in [2, 5]), seeded."""
    rng = np.random.default_rng(np.random.SeedSequence([int(subject_seed_value), 8]))
    return [int(d) for d in rng.integers(MIN_DAYS_BETWEEN_SESSIONS,
                                         MAX_DAYS_BETWEEN_SESSIONS + 1, max(n_sessions - 1, 0))]
