"""The recommendation rule (nmes.recommend): model's pick, incumbent or fallback."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nmes.control import RiseGains
from nmes.metrics import model_tracking
from nmes.narx import NarxMlp
from nmes.pipeline import rank_gains
from nmes.recommend import (
    AGREEMENT_Z,
    FALLBACK_GAINS,
    FALLBACK_SOURCE,
    PICK_NEEDS_TRACKING,
    PROBE_SOURCE,
    models_agree,
    predicted_gain,
    recommend,
    recommended,
)
from nmes.trust import tuning_box
from nmes.tuning import INCUMBENT_SOURCE, Candidate, IgaSettings, TuningResult, simulate_gains
from tests.unit.test_simulation import first_order_model

PW = {"pw0_us": 120.0, "pw_upper_us": 300.0, "duration_s": 10.0}
RULE = {**PW, "probes": 0}  # the rule on the given candidates alone


@pytest.fixture(scope="module")
def models() -> list[NarxMlp]:
    # two members: a fallback simulated on them has one RMSE per member
    return [first_order_model(seed=0), first_order_model(seed=1)]


@pytest.fixture(scope="module")
def fallback_rmse(models: list[NarxMlp]) -> list[float]:
    sim = simulate_gains(models, [FALLBACK_GAINS], "sine", "healthy", box=tuning_box(), **PW)
    return [float(c.breakdown.rmse_deg[0]) for c in sim.costs]


def _result(models: list[NarxMlp], candidates: list[Candidate],
            settings: dict[str, object] | None = None) -> TuningResult:
    sim = simulate_gains(models, [FALLBACK_GAINS], "sine", "healthy", box=tuning_box(), **PW)
    return TuningResult(optimizer="iga", reference="sine", condition="healthy", seed=0,
                        candidates=candidates, evaluations=0, reference_evaluations=0,
                        elapsed_s=0.0, t_s=sim.t_s, ref_deg=sim.ref_deg, box=tuning_box(),
                        settings=dict(settings or {}))


def _candidate(result_t: np.ndarray, angle: np.ndarray, member_rmse: list[float],
               gains: tuple[float, float, float, float] = (2.0, 3.0, 20.0, 4.0),
               source: str = "") -> Candidate:
    mean = float(np.mean(member_rmse)) if member_rmse else 0.0
    return Candidate(gains=RiseGains(*gains), cost=mean, rmse_deg=mean, transient_rmse_deg=0.0,
                     fast_cost=0.0, t_s=result_t, angle_deg=angle, pw_us=np.zeros_like(angle),
                     members=len(member_rmse), member_rmse_deg=tuple(member_rmse),
                     source=source)


def _better(fallback_rmse: list[float], by_deg: float) -> list[float]:
    """Member RMSEs that agree on a gain of ``by_deg`` over the fallback (no spread)."""
    return [float(np.mean(fallback_rmse)) - by_deg] * len(fallback_rmse)


def _shell(models: list[NarxMlp]) -> TuningResult:
    return _result(models, [])


def test_the_models_pick_when_they_agree_and_it_tracks(models: list[NarxMlp],
                                                       fallback_rmse: list[float]) -> None:
    shell = _shell(models)
    good = _candidate(shell.t_s, shell.ref_deg.copy(), _better(fallback_rmse, 3.0))
    out = recommend(replace(shell, candidates=[good]), models, **RULE)
    rec = out.settings["recommendation"]
    assert rec["kind"] == "model" and rec["index"] == 0
    assert rec["models_agree"] and rec["tracks_on_model"]
    assert recommended(out) is out.candidates[0]
    # the fallback is on the list all the same, simulated on the models, marked
    fb = out.candidates[-1]
    assert fb.source == FALLBACK_SOURCE and fb.gains.as_tuple() == FALLBACK_GAINS
    assert fb.member_rmse_deg == pytest.approx(fallback_rmse)
    assert out.reference_evaluations == 1 and "predicted" in rec["reason"]


def test_the_fallback_when_the_models_disagree(models: list[NarxMlp],
                                               fallback_rmse: list[float]) -> None:
    shell = _shell(models)
    # the members' mean predicts a gain of 1 deg, but they spread by 2 deg around it
    mean_fb = float(np.mean(fallback_rmse))
    split = _candidate(shell.t_s, shell.ref_deg.copy(), [mean_fb - 3.0, mean_fb + 1.0])
    out = recommend(replace(shell, candidates=[split]), models, **RULE)
    rec = out.settings["recommendation"]
    assert rec["kind"] == "fallback" and not rec["models_agree"] and rec["tracks_on_model"]
    assert out.candidates[rec["index"]].source == FALLBACK_SOURCE
    assert recommended(out).gains.as_tuple() == FALLBACK_GAINS
    assert "empirical set 1" in rec["reason"] and "do not agree" in rec["reason"]


def test_a_pick_that_does_not_track_on_the_models_is_said_so(
        models: list[NarxMlp], fallback_rmse: list[float]) -> None:
    shell = _shell(models)
    # every member predicts a lower RMSE, but the mean response sits 8 deg off the reference
    off = _candidate(shell.t_s, shell.ref_deg + 8.0, _better(fallback_rmse, 3.0))
    out = recommend(replace(shell, candidates=[off]), models, **RULE)
    rec = out.settings["recommendation"]
    assert not PICK_NEEDS_TRACKING  # measured: docs/tuning.md, "The recommendation"
    assert rec["kind"] == "model" and rec["models_agree"] and not rec["tracks_on_model"]
    assert "does not stay within 5 deg" in rec["reason"]


def test_agreement_is_a_gain_larger_than_the_members_spread() -> None:
    t = np.arange(3.0)
    fb = _candidate(t, t, [5.0, 5.0, 5.0, 6.0])
    # every member predicts a gain, of 1.5 deg on average, but they spread by 2 deg: the sign
    # alone is not agreement (a HillKnee of the design seeds oscillated on such a pick)
    assert not models_agree(_candidate(t, t, [1.0, 3.0, 4.5, 5.9]), fb)
    assert predicted_gain([1.0, 3.0, 4.5, 5.9], [5.0, 5.0, 5.0, 6.0]) < AGREEMENT_Z
    # one member biased on every gain set moves both alike: a clear gain still agrees
    assert models_agree(_candidate(t, t, [3.0, 3.2, 3.1, 9.0]),
                        _candidate(t, t, [5.0, 5.2, 5.1, 10.0]), z=0.5)
    assert models_agree(_candidate(t, t, [2.0, 2.1, 2.0, 2.9]), fb)


@pytest.mark.slow  # the probe sets on the fast path (its kernel's first call)
def test_the_pick_is_the_lowest_predicted_rmse_the_models_agree_on(
        models: list[NarxMlp], fallback_rmse: list[float]) -> None:
    shell = _shell(models)
    # the tuner's best by its cost first; the second predicts a lower RMSE on both members
    first = _candidate(shell.t_s, shell.ref_deg.copy(), _better(fallback_rmse, 2.0))
    second = _candidate(shell.t_s, shell.ref_deg.copy(), _better(fallback_rmse, 3.0),
                        gains=(3.0, 3.0, 25.0, 5.0))
    out = recommend(replace(shell, candidates=[first, second]), models, **RULE)
    rec = out.settings["recommendation"]
    assert rec["kind"] == "model" and out.candidates[rec["index"]] is second
    # a probe set drawn in the box becomes the pick only if the members agree on it, on the
    # reference path too
    probed = recommend(replace(shell, candidates=[first]), models, **{**PW, "probes": 8})
    rec = probed.settings["recommendation"]
    picked = probed.candidates[rec["index"]]
    assert picked.source in ("", PROBE_SOURCE)
    if picked.source == PROBE_SOURCE:
        assert models_agree(picked, probed.candidates[1]) and picked.rmse_deg < first.rmse_deg


def test_the_incumbent_when_kept_and_as_the_fallback(models: list[NarxMlp],
                                                     fallback_rmse: list[float]) -> None:
    shell = _shell(models)
    inc_gains = (1.5, 2.5, 25.0, 4.0)
    inc = _candidate(shell.t_s, shell.ref_deg.copy(), [3.0, 3.0], inc_gains, INCUMBENT_SOURCE)
    tuned = _candidate(shell.t_s, shell.ref_deg.copy(), [1.0, 1.0])
    note = {"kept": True, "recorded_rmse_deg": 3.1}
    kept = recommend(replace(shell, candidates=[inc, tuned], settings={"incumbent": note}),
                     models, **RULE)
    rec = kept.settings["recommendation"]
    assert rec["kind"] == "incumbent" and rec["index"] == 0
    assert len(kept.candidates) == 2  # the incumbent is the fallback: nothing appended
    assert "3.1 deg recorded" in rec["reason"]
    # the tuner's best replaced the incumbent, but a member predicts it worse than the
    # incumbent: back to the best run so far
    doubtful = _candidate(shell.t_s, shell.ref_deg.copy(), [2.0, 3.5])
    out = recommend(replace(shell, candidates=[doubtful, inc],
                            settings={"incumbent": {**note, "kept": False}}), models, **RULE)
    rec = out.settings["recommendation"]
    assert rec["kind"] == "fallback" and rec["index"] == 1
    assert recommended(out).gains.as_tuple() == inc_gains and len(out.candidates) == 2
    assert "best run so far" in rec["reason"]


def test_agreement_needs_every_member_finite() -> None:
    t = np.arange(3.0)
    fb = _candidate(t, t, [5.0, 5.0])
    assert not models_agree(_candidate(t, t, [1.0, float("nan")]), fb)
    assert models_agree(_candidate(t, t, [1.0, 1.0]), fb)
    assert not models_agree(_candidate(t, t, [5.0, 5.0]), fb)  # no gain
    assert not models_agree(_candidate(t, t, []), _candidate(t, t, []))


@pytest.mark.slow  # an IGA tuning on two models
def test_rank_gains_recommends_and_lists_the_fallback(models: list[NarxMlp]) -> None:
    class Ensemble:
        narx = models

    out = rank_gains(Ensemble(), reference="sine", condition="healthy",  # type: ignore[arg-type]
                     rho_min_us=120.0, pw_upper_us=300.0, seed=3, box=tuning_box(),
                     duration_s=10.0, preset=IgaSettings(population=6, mutation_rate=0.3,
                                                         generations=4,
                                                         complete_generations=2))
    rec = out.settings["recommendation"]
    assert rec["kind"] in ("model", "fallback")
    sources = [c.source for c in out.candidates]
    assert sources.count(FALLBACK_SOURCE) == 1
    assert out.candidates[sources.index(FALLBACK_SOURCE)].gains.as_tuple() == FALLBACK_GAINS
    assert recommended(out) is out.candidates[rec["index"]]
    # the stored judgement is the clinic's
    pick = out.candidates[rec["index"]] if rec["kind"] == "model" else out.candidates[0]
    assert rec["tracks_on_model"] == model_tracking(out.t_s, out.ref_deg, pick.angle_deg,
                                                    "sine").tracks
    assert out.to_dict()["candidates"][sources.index(FALLBACK_SOURCE)]["source"] == \
        FALLBACK_SOURCE
