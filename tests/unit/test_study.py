"""The in-silico study: session roles, training-set selection, tables, and the quick study."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nmes.control import STIMULATOR_PW_LIMIT_US
from nmes.identification import IdentificationConfig
from nmes.plant import VirtualKnee
from nmes.protocols import session_pw_upper_us
from nmes.study import (
    EMPIRICAL_GAINS,
    SessionOptions,
    SessionOutcome,
    SubjectSpec,
    cohort,
    empirical_gains,
    run_order,
    run_study,
    session_summary,
    simulate_session,
    simulate_subject,
    subject_seed,
    tables,
    write_study,
)
from nmes.study.cohort import days_between_sessions, session_seeds
from nmes.study.session import roman

# A tiny network trained in a fraction of a second: the tests of the pipeline's bookkeeping do
# not need a good model, only a real one.
TINY = IdentificationConfig(name="tiny", hidden_units=4, objective="free_run", max_epochs=2,
                            lbfgs_iter=5, pw_lags=2, angle_lags=2, window_samples=20,
                            windows_per_epoch=32, batch_windows=32)
TINY_OPTIONS = SessionOptions(identification_config=TINY, run_s=10.0, identification_s=12.0,
                              ensemble_members=2)
IDENTIFICATION_RUNS = ["identification", "identification-closed-loop1",
                       "identification-closed-loop2"]
"""Names (after the session's prefix) of the first session's identification recordings: the
open-loop excitation and the two closed-loop segments."""


# --- protocol constants and cohort -----------------------------------------------------------

def test_empirical_gains_are_the_papers_five_sets_in_session_order() -> None:
    assert [g.as_tuple() for g in EMPIRICAL_GAINS] == [
        (1, 2, 30, 5), (0.5, 1, 30, 1.5), (0.8, 1.2, 20.5, 2.5), (5, 2, 15, 3), (4, 7, 25, 8)]
    assert empirical_gains(2) == EMPIRICAL_GAINS[2]
    assert empirical_gains(5) == EMPIRICAL_GAINS[0]  # a sixth session cycles
    with pytest.raises(ValueError, match="session_index"):
        empirical_gains(-1)


def test_cohort_has_the_papers_sessions_and_stable_individual_seeds() -> None:
    full = cohort(0)
    assert [(s.name, s.condition, s.sessions) for s in full] == [
        ("H1", "healthy", 5), ("H2", "healthy", 5), ("H3", "healthy", 5), ("H4", "healthy", 5),
        ("H5", "healthy", 3), ("H6", "healthy", 2), ("H7", "healthy", 2), ("P1", "sci", 1),
        ("P2", "sci", 1)]
    quick = {s.name: s for s in cohort(0, quick=True)}
    assert set(quick) == {"H1", "P1"} and quick["H1"].sessions == 2
    by_name = {s.name: s for s in full}
    assert quick["H1"].seed == by_name["H1"].seed == subject_seed(0, "H1") == 1
    assert len({s.seed for s in full + cohort(1)}) == 18  # no individual shared across seeds
    with pytest.raises(ValueError, match="unknown subject"):
        subject_seed(0, "H9")
    with pytest.raises(ValueError, match="condition"):
        SubjectSpec("X", "elderly", 1, 1)


def test_cohort_with_more_sessions_than_the_paper() -> None:
    long = cohort(0, sessions=8)
    assert [s.name for s in long] == [s.name for s in cohort(0)]
    assert all(s.sessions == 8 for s in long)
    assert [s.seed for s in long] == [s.seed for s in cohort(0)]
    assert [s.sessions for s in cohort(0, quick=True, sessions=3)] == [3, 3]
    with pytest.raises(ValueError, match="sessions"):
        cohort(0, sessions=0)


def test_sessions_are_at_least_48_h_apart_and_seeds_are_reproducible() -> None:
    days = days_between_sessions(1, 5)
    assert len(days) == 4 and all(2 <= d <= 5 for d in days)
    assert days == days_between_sessions(1, 5)
    a, b = session_seeds(1, 0), session_seeds(1, 1)
    assert a == session_seeds(1, 0) and a != b
    assert len(set(a.values())) == 3


def test_clinician_upper_bound_leaves_headroom_and_respects_the_stimulator() -> None:
    assert 200 < session_pw_upper_us(200.0) <= STIMULATOR_PW_LIMIT_US
    assert session_pw_upper_us(390.0) == STIMULATOR_PW_LIMIT_US
    with pytest.raises(ValueError, match="rho_max_us"):
        session_pw_upper_us(float("nan"))


def test_run_order_is_counterbalanced_within_and_across_sessions() -> None:
    for k in range(5):
        order = run_order(k)
        assert sorted(order) == [("sine", "empirical"), ("sine", "tuned"),
                                 ("step", "empirical"), ("step", "tuned")]
        assert [ref for ref, _ in order] == ["sine", "sine", "step", "step"]
        firsts = [order[0][1], order[2][1]]
        assert sorted(firsts) == ["empirical", "tuned"]  # each gain set leads once
        assert run_order(k + 1)[0][1] != order[0][1]   # and the lead alternates per session


def test_roman_session_labels() -> None:
    assert [roman(n) for n in (1, 2, 3, 4, 5, 9, 14)] == ["i", "ii", "iii", "iv", "v", "ix",
                                                          "xiv"]
    with pytest.raises(ValueError):
        roman(0)


# --- one subject's pipeline (tiny model) -----------------------------------------------------

@pytest.fixture(scope="module")
def sci_history() -> list[SessionOutcome]:
    """Two sessions of a virtual SCI subject (30 s runs) with the tiny model."""
    return simulate_subject(SubjectSpec("P9", "sci", 2, 5), options=TINY_OPTIONS)


def _roles(outcome: SessionOutcome) -> list[str]:
    return [r.role for r in outcome.recordings]


# two whole sessions of the study's pipeline (module fixture): about 20 s on an idle 2-core
# machine; tests/unit/test_pipeline.py covers the pipeline fast
@pytest.mark.slow
def test_session_roles_follow_the_protocol(sci_history: list[SessionOutcome]) -> None:
    first, later = sci_history
    controlled = {"tuned", "empirical"}
    for outcome, ident_roles in ((first, ["identification"] * 3),
                                 (later, ["comparison_identification"])):
        roles = _roles(outcome)
        n_rho = roles.count("rho_test")
        assert n_rho >= 2 and roles[:n_rho] == ["rho_test"] * n_rho
        n_id = n_rho + len(ident_roles)
        assert roles[n_rho:n_id] == ident_roles
        assert [(r.reference, r.gain_set) for r in outcome.runs] == run_order(
            outcome.session_index)
        assert [r for r in roles[n_id:]] == [g for _, g in run_order(outcome.session_index)]
        assert set(roles[n_id:]) == controlled
    # the closed-loop segments add at most 20 s of stimulation to the first session
    segments = [r.recording for r in first.recordings if "closed-loop" in r.recording.name]
    assert len(segments) == 2 and sum(s.t_s[-1] + s.ts_s for s in segments) <= 20.0 + 1e-9
    assert all(np.max(s.pw_us) <= first.pw_upper_us and np.min(s.pw_us) >= 0 for s in segments)
    assert first.ensemble is not None and len(first.ensemble.members) == 2
    assert first.tuning["sine"].settings["members"] == 2
    assert later.days_since_previous is not None and later.days_since_previous >= 2
    assert first.tuning["sine"].settings["preset"] == "first-session"
    assert later.tuning["step"].settings["preset"] == "later-session"
    assert first.empirical == EMPIRICAL_GAINS[0] and later.empirical == EMPIRICAL_GAINS[1]


# two whole sessions of the study's pipeline (module fixture): about 20 s on an idle 2-core
# machine; tests/unit/test_pipeline.py covers the pipeline fast
@pytest.mark.slow
def test_later_sessions_train_on_identification_and_tuned_runs_only(
        sci_history: list[SessionOutcome]) -> None:
    first, later = sci_history
    ident = [f"P9-s1-{name}" for name in IDENTIFICATION_RUNS]
    assert first.model.recording_ids == ident
    tuned_first = [r.recording.name for r in first.runs if r.gain_set == "tuned"]
    assert later.model.recording_ids == [*ident, *tuned_first]
    assert all("empirical" not in rid and "comparison" not in rid
               for rid in later.model.recording_ids)
    # what a session hands to the next: identification (session 1 only), tuned and empirical
    assert [r.role for r in first.history] == ["identification"] * 3 + [
        g for _, g in run_order(0)]
    assert "identification" not in [r.role for r in later.history]


# two whole sessions of the study's pipeline (module fixture): about 20 s on an idle 2-core
# machine; tests/unit/test_pipeline.py covers the pipeline fast
@pytest.mark.slow
def test_current_only_model_is_trained_on_the_sessions_identification_run(
        sci_history: list[SessionOutcome]) -> None:
    first, later = sci_history
    assert first.comparison is None
    cmp_ = later.comparison
    assert cmp_ is not None
    assert cmp_.model.recording_ids == ["P9-s2-comparison_identification"]
    assert set(cmp_.runs) == {"sine", "step"}
    for ref, run in cmp_.runs.items():
        real = later.run(ref, "tuned")
        assert run.order == real.order and run.gains == cmp_.gains[ref]
        assert len(run.recording) == len(real.recording)
    # the held-out report of both models is on the session's real tuned runs
    assert later.model.report is not None and cmp_.model.report is not None
    held = [r["name"] for r in later.model.report.per_recording]
    assert held == [r["name"] for r in cmp_.model.report.per_recording]
    assert held == [r.recording.name for r in later.runs if r.gain_set == "tuned"]


# two whole sessions of the study's pipeline (module fixture): about 20 s on an idle 2-core
# machine; tests/unit/test_pipeline.py covers the pipeline fast
@pytest.mark.slow
def test_a_session_is_reproducible_from_its_seed(sci_history: list[SessionOutcome]) -> None:
    again = simulate_session(VirtualKnee.from_preset("sci", 5), subject="P9", session_index=0,
                             seed=5, options=TINY_OPTIONS)
    first = sci_history[0]
    for a, b in zip(first.runs, again.runs, strict=True):
        assert a.gains == b.gains
        np.testing.assert_array_equal(a.recording.angle_deg, b.recording.angle_deg)


def test_a_later_session_without_past_data_is_refused() -> None:
    knee = VirtualKnee.from_preset("sci", 5)
    with pytest.raises(ValueError, match="past data"):
        simulate_session(knee, subject="P9", session_index=1, seed=5, options=TINY_OPTIONS)


# two whole sessions of the study's pipeline (module fixture): about 20 s on an idle 2-core
# machine; tests/unit/test_pipeline.py covers the pipeline fast
@pytest.mark.slow
def test_outputs_are_written(sci_history: list[SessionOutcome], tmp_path: Path) -> None:
    paths = write_study({"P9": sci_history}, tmp_path, {"title": "test", "seed": 5})
    doc = json.loads(paths["json"].read_text())
    assert [s["label"] for s in doc["sessions"]] == ["i", "ii"]
    assert set(doc["headline"]) == {"sine", "step"}
    md = paths["markdown"].read_text()
    for heading in ("Sine reference", "Step reference", "Identification", "Gains per session",
                    "current-session model"):
        assert heading in md
    assert "| P9 | Avg. (std) |" in md
    page = paths["subject-P9"].read_text()
    # four runs per session, plus the two counterfactual runs of the later session
    assert page.count('class="plotly-graph-div"') == 10
    assert "model (simulated)" in page
    # the bar plots and the learning curves, per reference
    assert paths["html"].read_text().count('class="plotly-graph-div"') == 4


# --- table formatting ------------------------------------------------------------------------

def test_cli_refuses_an_unwritable_out_folder_before_simulating(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from nmes_cli.main import main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert main(["study", "--quick", "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr()
    assert "cannot write to --out" in err.err and "In-silico study" not in err.out
    assert main(["study", "--quick", "--workers", "0", "--out", str(tmp_path)]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    assert main(["study", "--quick", "--seed", "3", "--cohort", "evaluation",
                 "--out", str(tmp_path)]) == 2
    assert "--seed or --cohort, not both" in capsys.readouterr().err
    assert main(["study", "--quick", "--oracle", "--ceiling-runs", "0",
                 "--out", str(tmp_path)]) == 2
    assert "--ceiling-runs must be at least 1" in capsys.readouterr().err


def test_mean_std_reproduces_the_papers_averages() -> None:
    # Table 2, H1 sine: empirical 8.62 (2.87), proposed 5.26 (1.46); H2 empirical TEC 46 (12)
    assert tables.fmt_mean_std([7.494, 8.752, 14.092, 6.377, 6.383]) == "8.62 (2.87)"
    assert tables.fmt_mean_std([5.830, 5.933, 7.337, 3.629, 3.562]) == "5.26 (1.46)"
    assert tables.fmt_mean_std([60, 60, 35, 40, 33], 0) == "46 (12)"
    # NC sessions are left out; one value has no std; none is NC (H3, H5, H7 of Table 2)
    assert tables.fmt_mean_std([None, 9.221, None, 3.775, 19.096]) == "10.70 (6.34)"
    assert tables.fmt_mean_std([None, 8.070, None]) == "8.07 (*)"
    assert tables.fmt_mean_std([None, None]) == "NC"
    assert tables.fmt(None) == "NC" and tables.fmt(5.2612) == "5.261"


def _summary(subject: str, session: int, sine: tuple[float | None, float | None],
             step: tuple[float | None, float | None]) -> dict[str, Any]:
    def run(rmse: float | None, ref: str) -> dict[str, Any]:
        return {"rmse_deg": rmse, "tec_s": None if rmse is None else 60.0,
                "avstd_op_deg": None if rmse is None or ref == "sine" else [39.5, 1.25]}
    return {"subject": subject, "session": session, "label": roman(session),
            "runs": {"sine": {"empirical": run(sine[0], "sine"), "tuned": run(sine[1], "sine")},
                     "step": {"empirical": run(step[0], "step"), "tuned": run(step[1], "step")}}}


def test_tracking_tables_show_nc_and_averages_per_subject() -> None:
    sessions = [_summary("H1", 1, (None, 5.0), (8.0, 6.0)),
                _summary("H1", 2, (9.0, 4.0), (7.0, 5.0)),
                _summary("P1", 1, (9.15, 2.98), (None, 6.0))]
    sine = tables.tracking_rows(sessions, "sine")
    assert sine[0] == ["H1", "i", "NC", "NC", "5.000", "60"]
    assert sine[2] == ["H1", "Avg. (std)", "9.00 (*)", "60 (*)", "4.50 (0.50)", "60 (0)"]
    assert sine[3] == ["P1", "i", "9.150", "60", "2.980", "60"]  # one session: no Avg. row
    assert len(sine) == 4
    step = tables.tracking_rows(sessions, "step")
    assert step[0][4] == "39.50 (1.25)" and step[3][2:5] == ["NC", "NC", "NC"]
    assert step[2][4] == "-"
    assert len(tables.tracking_header("step")) == len(step[0])
    md = tables.markdown_table(tables.tracking_header("sine"), sine)
    assert md.splitlines()[1] == "|---|---|---|---|---|---|"


def test_headline_means_ratio_and_nc_counts() -> None:
    sessions = [_summary("H1", 1, (None, 5.0), (8.0, 6.0)),
                _summary("H1", 2, (9.0, 4.0), (7.0, 5.0))]
    h = tables.headline(sessions)
    assert h["sine"]["empirical"] == {"runs": 2, "nc": 1, "mean_rmse_deg": 9.0,
                                      "std_rmse_deg": 0.0}
    assert h["sine"]["tuned"]["mean_rmse_deg"] == pytest.approx(4.5)
    assert h["sine"]["ratio_tuned_to_empirical"] == pytest.approx(0.5)
    assert h["step"]["ratio_tuned_to_empirical"] == pytest.approx(5.5 / 7.5)
    by = h["sine"]["by_session"]
    assert [row["session"] for row in by] == [1, 2]
    assert by[0]["empirical"] == {"runs": 1, "nc": 1, "mean_rmse_deg": None}
    assert by[1]["tuned"]["mean_rmse_deg"] == pytest.approx(4.0)
    assert tables.by_session_rows(h)[0][:4] == ["1", "1", "NC (1 NC)", "5.00"]


# --- the study itself ------------------------------------------------------------------------

@pytest.mark.slow
def test_results_do_not_depend_on_the_number_of_workers() -> None:
    subjects = [SubjectSpec("P1", "sci", 1, 8), SubjectSpec("P2", "sci", 2, 9)]
    serial = run_study(subjects, workers=1, options=TINY_OPTIONS)
    pooled = run_study(subjects, workers=2, options=TINY_OPTIONS)
    assert list(pooled.results) == ["P1", "P2"]

    def numbers(study: Any) -> list[dict[str, Any]]:
        out = []
        for outs in study.results.values():
            for o in outs:
                s = session_summary(o)
                s.pop("elapsed_s")
                s["identification"].pop("train_s")
                for t in s["tuning"].values():
                    t.pop("elapsed_s")
                out.append(s)
        return out

    assert numbers(serial) == numbers(pooled)


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    """``nmes study --quick --seed 0 --ranking-sets 0`` run once: its folder, study.json and what
    it printed. The ranking check runs on copies of the knee and leaves the runs as they are
    (tests/unit/test_prediction.py shows it on a session, with a tiny model), so the runs this
    test judges are those of ``nmes study --quick``; the check itself roughly doubles the
    time."""
    import contextlib
    import io

    from nmes_cli.main import main

    out = tmp_path_factory.mktemp("quick-study")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["study", "--quick", "--seed", "0", "--ranking-sets", "0",
                     "--out", str(out)]) == 0
    return out, json.loads((out / "study.json").read_text()), printed.getvalue()


@pytest.mark.slow
def test_quick_study_writes_tables_and_plots_and_tracks_at_least_as_often(
        quick_study: tuple[Path, dict[str, Any], str]) -> None:
    out, doc, printed = quick_study
    assert len(doc["sessions"]) == 3
    for ref, d in doc["headline"].items():
        assert d["tuned"]["nc"] <= d["empirical"]["nc"], (ref, d)
    for name in ("tables.md", "report.html", "subject-H1.html", "subject-P1.html"):
        assert (out / name).stat().st_size > 0
    assert "ratio" in printed
    for ref, d in doc["headline"].items():  # issue 25's keys (no ceiling without --oracle)
        for key in tables.HEADLINE_KEYS:
            value = tables.headline_value(d, key)
            assert (value is None) == (key == "ratio_tuned_to_ceiling"), (ref, key)
        assert d["nc"]["runs"] == 3


@pytest.mark.slow
def test_plant_oracle_tunes_on_copies_of_the_knee_without_touching_the_session() -> None:
    options = replace(TINY_OPTIONS, plant_oracle=True)
    with_oracle = simulate_session(VirtualKnee.from_preset("sci", 5), subject="P9",
                                   session_index=0, seed=5, options=options)
    plain = simulate_session(VirtualKnee.from_preset("sci", 5), subject="P9", session_index=0,
                             seed=5, options=TINY_OPTIONS)
    assert with_oracle.oracle is not None and plain.oracle is None
    assert set(with_oracle.oracle) == {"sine", "step"}
    for ref, run in with_oracle.oracle.items():
        real = with_oracle.run(ref, "tuned")
        assert run.order == real.order and run.metrics.duration_s == real.metrics.duration_s
        np.testing.assert_array_equal(real.recording.angle_deg,
                                      plain.run(ref, "tuned").recording.angle_deg)
    assert [r.role for r in with_oracle.recordings] == [r.role for r in plain.recordings]
    summary = session_summary(with_oracle)
    assert set(summary["plant_oracle"]) == {"sine", "step"}
    assert tables.oracle_rows([summary])[0][:2] == ["P9", "i"]


def test_replace_keeps_subject_spec_validation() -> None:
    with pytest.raises(ValueError, match="sessions"):
        replace(SubjectSpec("H1", "healthy", 1, 1), sessions=0)
