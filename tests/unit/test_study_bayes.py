"""The study's Bayesian tuner: later sessions take the gains of nmes.bayes.propose."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nmes.bayes import (
    PROPOSAL_OVER_MODEL_P,
    SafetySettings,
    in_trust_region,
    proposal_preferred,
    scale,
)
from nmes.study import SessionOptions, SessionOutcome, SubjectSpec, simulate_subject, write_study
from tests.unit.test_study import TINY_OPTIONS


@pytest.fixture(scope="module")
def bayes_history() -> list[SessionOutcome]:
    """Three sessions of a virtual healthy subject (10 s runs, tiny model), Bayesian tuner."""
    opts = replace(TINY_OPTIONS, tuner="bayes", compare_current_only=False)
    return simulate_subject(SubjectSpec("H9", "healthy", 3, 7), options=opts)


# three whole sessions with the Bayesian tuner (module fixture); test_bayes.py covers propose fast
@pytest.mark.slow
def test_later_sessions_run_the_proposal_from_past_runs_within_their_trust_region(
        bayes_history: list[SessionOutcome]) -> None:
    outcomes = bayes_history
    assert outcomes[0].proposals == {}
    evidence = {ref: list(obs) for ref, obs in outcomes[0].observations().items()}
    proposed = 0
    for o in outcomes[1:]:
        for ref, p in o.proposals.items():
            proposed += 1
            # the proposal is run only where the GPs prefer it to the IGA's pick they assessed
            iga_pick = o.tuning[ref].best.gains
            assert p.assessments[0].gains == iga_pick
            ran = proposal_preferred(p)
            assert ran == (p.assessments[0].p_proposal_better >= PROPOSAL_OVER_MODEL_P)
            assert o.tuned_gains[ref] == (p.gains if ran else iga_pick) == o.run(ref, "tuned").gains
            past = evidence[ref]
            assert p.own_runs == len(past) == 2 * o.session_index
            safe = [x.gains for x in past if x.safe(SafetySettings())]
            box = o.tuning[ref].box
            z = scale(np.array(p.gains.as_tuple()), box)
            assert in_trust_region(z, scale(np.array(safe), box), p.settings["trust_radius"])[0]
            # the tuned run is simulated with the gains it ran
            assert o.run(ref, "tuned").simulated_angle_deg.shape == o.run(ref, "tuned") \
                .recording.angle_deg.shape
        for ref, obs in o.observations().items():
            evidence[ref].extend(obs)
    assert proposed >= 2


# three whole sessions with the Bayesian tuner (module fixture); test_bayes.py covers propose fast
@pytest.mark.slow
def test_study_outputs_carry_the_proposals_and_the_learning_curve(
        bayes_history: list[SessionOutcome], tmp_path: Path) -> None:
    paths = write_study({"H9": bayes_history}, tmp_path, {"title": "test", "tuner": "bayes"})
    doc = json.loads(paths["json"].read_text())
    later = doc["sessions"][1]
    assert later["bayes_proposals"]
    for ref, p in later["bayes_proposals"].items():
        assert (p["gains"] == later["tuned_gains"][ref]) == p["run"] and p["own_runs"] == 2
    assert [r["session"] for r in doc["headline"]["sine"]["by_session"]] == [1, 2, 3]
    assert "Learning curve, step reference" in paths["html"].read_text()


def test_an_unknown_tuner_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown tuner"):
        SessionOptions(tuner="gradient")
