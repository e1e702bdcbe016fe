"""The session pipeline: training-data selection, hold-out, resampling, seeding, ranked gains."""

from __future__ import annotations

import numpy as np
import pytest

from nmes.bayes import RunObservation
from nmes.control import RiseController
from nmes.identification import IdentificationConfig
from nmes.pipeline import (
    FIRST_SESSION,
    HOLDOUT_FRACTION,
    HistoryRun,
    SessionRequest,
    at_model_ts,
    pipeline_seeds,
    prepare_session,
    train_session_model,
    training_runs,
)
from nmes.plant import VirtualKnee
from nmes.protocols import ControlledRun, IdentificationRun, execute
from nmes.recordings import Recording
from nmes.trust import tuning_box
from nmes.tuning import IgaSettings

TINY = IdentificationConfig(name="tiny", hidden_units=4, objective="free_run", max_epochs=2,
                            lbfgs_iter=5, window_samples=20, windows_per_epoch=32,
                            batch_windows=32)
TINY_IGA = IgaSettings(population=4, mutation_rate=0.5, generations=2, restarts=1)


def _run(name: str, duration_s: float = 2.0, ts_s: float = 0.02) -> Recording:
    t = np.arange(0.0, duration_s, ts_s)
    return Recording(t, np.zeros_like(t), np.sin(t), 100.0 + 10 * np.cos(t), name=name)


def test_training_data_are_identification_and_tuned_runs_in_order() -> None:
    r = [_run(f"r{i}") for i in range(4)]
    history = [HistoryRun(r[0], "identification"), HistoryRun(r[1], "empirical"),
               HistoryRun(r[2], "tuned", run_id="42"), HistoryRun(r[3], "empirical")]
    assert [h.label for h in training_runs(history)] == ["r0", "42"]
    with pytest.raises(ValueError, match="unknown role 'sham'"):
        HistoryRun(r[0], "sham")


def test_seeds_are_reproducible_and_independent_per_reference() -> None:
    a = pipeline_seeds(3)
    assert a == pipeline_seeds(3) and a != pipeline_seeds(4)
    assert len({a.train, *a.tune.values()}) == 3
    with pytest.raises(ValueError, match="seed"):
        pipeline_seeds(-1)


def test_controlled_runs_are_resampled_to_the_model_ts() -> None:
    fast = _run("ctl", duration_s=3.0, ts_s=0.005)
    slow = at_model_ts(fast, 0.02)
    assert slow.ts_s == pytest.approx(0.02)
    assert len(slow) == 150
    np.testing.assert_allclose(slow.angle_deg, np.sin(slow.t_s), atol=1e-12)


def test_request_refuses_inconsistent_rho_values_and_unknown_references() -> None:
    h = [HistoryRun(_run("r0"), "identification")]
    with pytest.raises(ValueError, match="both or neither"):
        SessionRequest(h, "healthy", 120.0, None, FIRST_SESSION, 0)
    with pytest.raises(ValueError, match="rho_min_us < pw_upper_us"):
        SessionRequest(h, "healthy", 200.0, 150.0, FIRST_SESSION, 0)
    with pytest.raises(ValueError, match="unknown reference"):
        SessionRequest(h, "healthy", 120.0, 200.0, FIRST_SESSION, 0, references=("ramp",))


def test_no_training_data_is_refused() -> None:
    with pytest.raises(ValueError, match="no training data"):
        train_session_model([HistoryRun(_run("e"), "empirical")], config=TINY, seed=0)


@pytest.fixture(scope="module")
def knee_history() -> list[HistoryRun]:
    """An identification run and a tuned and an empirical controlled run of a virtual knee."""
    knee = VirtualKnee.from_preset("healthy", 3)
    ident = execute(IdentificationRun(120.0, 160.0, "healthy", 1, duration_s=12.0), knee,
                    name="ident")
    knee.rest(60.0)
    runs = [HistoryRun(ident, "identification")]
    for role, gains in (("tuned", (2.0, 3.0, 30.0, 2.0)), ("empirical", (1.0, 2.0, 30.0, 5.0))):
        ctl = RiseController(*gains, pw0_us=120.0, pw_upper_us=200.0)
        runs.append(HistoryRun(execute(ControlledRun(ctl, "sine", "healthy", 6.0), knee,
                                       name=role), role))
        knee.rest(60.0)
    return runs


@pytest.mark.slow
def test_prepare_session_trains_reports_on_the_newest_samples_and_ranks_gains(
        knee_history: list[HistoryRun]) -> None:
    # a safe past step run moves the step's trust region (nmes.trust)
    evidence = {"step": [RunObservation((3.0, 4.0, 50.0, 2.0), 0, 3.0, 0.8, 0.0)]}
    request = SessionRequest(knee_history, "healthy", 120.0, 200.0, TINY_IGA, seed=7,
                             config=TINY, references=("step",), duration_s=5.0, members=2,
                             evidence=evidence)
    prepared = prepare_session(request)
    assert prepared.model.recording_ids == ["ident", "tuned"]
    assert len(prepared.model.members) == 2
    assert prepared.tuning["step"].settings["members"] == 2
    box = prepared.tuning["step"].box
    assert box == tuning_box(evidence["step"]) and box != tuning_box()
    assert all(box.contains(np.array([c.gains.as_tuple()]))[0]
               for c in prepared.tuning["step"].candidates)
    assert [h.role for h in prepared.training] == ["identification", "tuned"]
    report = prepared.model.report
    assert report is not None
    # the report is on the newest 15 % of the model samples: the end of the tuned run
    held = report.per_recording
    assert [r["name"] for r in held] == ["tuned"]
    assert prepared.model.seed == prepared.seeds.train
    # 12 s + 6 s at 0.02 s: the newest 15 % (135 samples) lie inside the 300 of the tuned run
    assert round(HOLDOUT_FRACTION * (600 + 300)) < 300
    assert set(prepared.tuning) == {"step"}
    # the safe step run is the incumbent: first unless the models predict a clear gain
    step = prepared.tuning["step"]
    kept = step.settings["incumbent"]["kept"]
    costs = [c.cost for c in step.candidates]
    assert costs[1:] == sorted(costs[1:])
    assert (step.best.gains.as_tuple() == (3.0, 4.0, 50.0, 2.0)) == kept
    # the same request gives the same model and the same gains
    again = prepare_session(request)
    assert again.best_gains() == prepared.best_gains()
    x = np.array([[130.0, 5.0]])
    for a, b in zip(again.model.narx, prepared.model.narx, strict=True):
        np.testing.assert_array_equal(a.predict(x), b.predict(x))


def test_without_rho_values_the_pipeline_trains_only(knee_history: list[HistoryRun]) -> None:
    prepared = prepare_session(SessionRequest(knee_history[:1], "healthy", None, None,
                                              FIRST_SESSION, seed=1, config=TINY))
    assert prepared.tuning == {} and prepared.model.recording_ids == ["ident"]
