"""Safe Bayesian optimisation of the gains (nmes.bayes) on small synthetic problems.

The synthetic patient has a known RMSE surface in the scaled box, RMSE = floor + 20 |z - z*|^2
(deg), a tracking margin that falls with the RMSE and, where a test needs it, a region that
rides the PW bound. The "model" is the same surface with its minimum elsewhere (a biased
prior, as the identified models are).
"""

from __future__ import annotations

import numpy as np
import pytest

from nmes.bayes import (
    ModelPrior,
    RunObservation,
    SafetySettings,
    expected_improvement,
    in_trust_region,
    model_prior,
    observation,
    propose,
    run_fractions,
    scale,
    unscale,
)
from nmes.bayes.gp import KernelParams, Points, ResidualGp
from nmes.tuning import DEFAULT_BOX

BOX = DEFAULT_BOX
Z_STAR = np.array([0.75, 0.65, 0.3, 0.55])
Z_MODEL = np.array([0.45, 0.35, 0.55, 0.45])


class Patient:
    """A synthetic patient in the scaled box; ``sat_from`` > 0 makes alpha1 above it ride the
    PW bound."""

    def __init__(self, z_star=Z_STAR, floor_deg=3.0, sat_from=None, noise=0.03, seed=0):
        self.z_star, self.floor_deg, self.sat_from = np.asarray(z_star), floor_deg, sat_from
        self.noise, self.rng = noise, np.random.default_rng(seed)

    def rmse(self, z):
        z = np.atleast_2d(z)
        return self.floor_deg + 20.0 * np.sum((z - self.z_star) ** 2, axis=1)

    def saturation(self, z):
        z = np.atleast_2d(z)
        if self.sat_from is None:
            return np.zeros(z.shape[0])
        return np.clip(3.0 * (z[:, 0] - self.sat_from) + 0.1, 0.0, 1.0)

    def run(self, gains, session, patient="", gain_set="tuned"):
        z = scale(gains, BOX)
        rmse = float(self.rmse(z)[0] * np.exp(self.rng.normal(0, self.noise)))
        return RunObservation(tuple(float(g) for g in np.ravel(gains)), session, rmse,
                              float(np.clip(1.0 - rmse / 25.0, 0, 1)),
                              float(self.saturation(z)[0]), patient, gain_set)


def biased_prior(z_model=Z_MODEL, saturation=None):
    def prior(gains):
        z = scale(gains, BOX)
        rmse = 4.0 + 20.0 * np.sum((z - z_model) ** 2, axis=1)
        sat = np.zeros(z.shape[0]) if saturation is None else saturation(z)
        return ModelPrior(rmse, np.clip(1.0 - rmse / 25.0, 0, 1), sat)
    return prior


def optimise(patient, start_z, n_steps, *, prior=None, population=(), seed=0, safety=None):
    obs = [patient.run(unscale(z, BOX)[0], 0) for z in start_z]
    proposals = []
    for k in range(1, n_steps + 1):
        p = propose(obs, prior or biased_prior(), session_index=k, population=population,
                    seed=seed + k, safety=safety, n_candidates=384)
        proposals.append(p)
        obs.append(patient.run(np.array(p.gains.as_tuple()), k))
    return obs, proposals


START = [np.array([0.3, 0.3, 0.6, 0.5]), np.array([0.15, 0.2, 0.6, 0.2])]


@pytest.mark.slow
def test_it_finds_the_minimum_of_a_known_function_within_15_runs():
    patient = Patient()
    obs, _ = optimise(patient, START, 15)
    true = patient.rmse(scale(np.array([o.gains for o in obs]), BOX))
    assert true[:2].min() > 6.0  # the start is far from the minimum (3 deg)
    assert true.min() <= 3.3, true.round(2)


def test_proposals_never_leave_the_trust_region_of_safe_runs():
    rng = np.random.default_rng(1)
    safety = SafetySettings()
    for trial in range(6):
        patient = Patient(sat_from=0.6, seed=trial)
        obs = [patient.run(unscale(rng.random(4), BOX)[0], 0) for _ in range(5)]
        safe = scale(np.array([o.gains for o in obs if o.safe(safety)]), BOX)
        # every trial has a safe run to centre the region on (1-5 of the 5 with these seeds):
        # a trial without one would check nothing
        assert safe.shape[0] > 0, trial
        # the model's best candidates far away must not be taken either
        p = propose(obs, biased_prior(z_model=rng.random(4)), session_index=1, seed=trial,
                    model_candidates=unscale(rng.random((5, 4)), BOX))
        z = scale(np.array(p.gains.as_tuple()), BOX)
        assert in_trust_region(z, safe, safety.trust_radius)[0]


def test_it_refuses_a_region_that_rides_the_pw_bound_although_the_rmse_is_lower_there():
    # the minimum (alpha1 at 0.95 box widths) lies where the PW rides the bound (alpha1 > 0.66)
    patient = Patient(z_star=[0.95, 0.6, 0.4, 0.5], sat_from=0.6)
    safety = SafetySettings(saturation_max=0.2)
    prior = biased_prior(z_model=np.array([0.9, 0.6, 0.4, 0.5]),
                         saturation=lambda z: np.clip(3.0 * (z[:, 0] - 0.6) + 0.1, 0, 1))
    obs, proposals = optimise(patient, [np.array([0.4, 0.5, 0.4, 0.5])], 10, prior=prior,
                              safety=safety)
    z = scale(np.array([o.gains for o in obs]), BOX)
    sat = patient.saturation(z)
    assert np.all(sat[1:] <= safety.saturation_max), sat.round(2)
    assert all(p.p_saturation <= safety.p_unsafe_max for p in proposals)
    assert z[1:, 0].max() > 0.55  # it does go up to the edge of the safe set


def test_a_learned_unsafe_region_is_refused_even_when_the_model_says_it_is_safe():
    patient = Patient(z_star=[0.95, 0.6, 0.4, 0.5], sat_from=0.5)
    # runs just inside and just beyond the edge: the beyond ones rode the bound
    obs = [patient.run(unscale([a, 0.6, 0.4, 0.5], BOX)[0], 0) for a in (0.4, 0.45, 0.6, 0.65)]
    safety = SafetySettings(saturation_max=0.2)
    assert [o.safe(safety) for o in obs] == [True, True, False, False]
    p = propose(obs, biased_prior(z_model=np.array([0.95, 0.6, 0.4, 0.5])), session_index=1,
                safety=safety)
    assert patient.saturation(scale(np.array(p.gains.as_tuple()), BOX))[0] <= 0.2
    assert p.p_saturation <= 0.05


@pytest.mark.slow
def test_population_prior_helps_the_first_proposals_of_a_new_patient():
    rng = np.random.default_rng(3)
    population = []
    for j in range(5):  # other patients of the condition: similar optimum, other levels
        other = Patient(z_star=Z_STAR + rng.normal(0, 0.04, 4), floor_deg=2.5 + j * 0.3,
                        seed=10 + j)
        population += [other.run(unscale(rng.random(4), BOX)[0], k, patient=f"P{j}")
                       for k in range(10)]
    with_pop, without = [], []
    for trial in range(4):
        new = Patient(z_star=Z_STAR + rng.normal(0, 0.04, 4), seed=20 + trial)
        for pop, out in ((population, with_pop), ((), without)):
            new.rng = np.random.default_rng(trial)
            obs, _ = optimise(new, START[:1], 3, population=pop, seed=trial)
            out.append(new.rmse(scale(np.array([o.gains for o in obs[1:]]), BOX)).min())
    # excess over the new patients' floor (3 deg) after 3 proposals from one mediocre run
    excess_with, excess_without = np.mean(with_pop) - 3.0, np.mean(without) - 3.0
    assert excess_with < 0.8 * excess_without, (with_pop, without)


def test_cold_start_without_any_own_run_starts_from_the_population_and_needs_one():
    other = Patient(seed=5)
    pop = [other.run(unscale([0.6, 0.5, 0.4, 0.5], BOX)[0], 0, patient="P1")]
    p = propose([], biased_prior(), session_index=0, population=pop)
    assert p.own_runs == 0 and p.population_runs == 1
    assert in_trust_region(scale(np.array(p.gains.as_tuple()), BOX),
                           scale(np.array([pop[0].gains]), BOX), 0.2)[0]
    with pytest.raises(ValueError, match="no safe run"):
        propose([], biased_prior(), session_index=0)


def test_proposal_reports_what_it_rests_on():
    patient = Patient()
    obs = [patient.run(unscale(z, BOX)[0], 0) for z in START]
    p = propose(obs, biased_prior(), session_index=1)
    d = p.to_dict()
    assert d["own_runs"] == 2 and d["population_runs"] == 0
    lo, hi = d["rmse_interval_deg"]
    assert lo < d["expected_rmse_deg"] < hi
    assert d["source"] in ("acquisition", "best_observed")
    assert BOX.contains(np.array(p.gains.as_tuple()))[0]


def test_expected_improvement_prefers_lower_mean_and_larger_spread():
    ei = expected_improvement(np.array([1.0, 0.5, 1.0]), np.array([0.1, 0.1, 0.5]), 1.0)
    assert ei[1] > ei[0] and ei[2] > ei[0]
    assert np.all(ei >= 0)


def test_gp_interpolates_its_observations_and_returns_to_the_prior_far_away():
    z = np.array([[0.2, 0.2, 0.2, 0.2], [0.8, 0.8, 0.8, 0.8]])
    pts = Points(z, np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros(2))
    params = KernelParams(offset_sd=0.0, session_sd=0.0, slope_sd=0.0, noise_sd=0.01)
    gp = ResidualGp(pts, np.array([1.0, -1.0]), np.zeros(2), params)
    mean, sd = gp.predict(pts, np.zeros(2))
    assert np.allclose(mean, [1.0, -1.0], atol=0.01) and np.all(sd < 0.05)
    far = Points(np.array([[0.2, 0.2, 0.2, 3.0]]), np.zeros(1), np.zeros(1, dtype=np.int64),
                 np.zeros(1), np.zeros(1))
    m_far, sd_far = gp.predict(far, np.array([5.0]))
    assert abs(m_far[0] - 5.0) < 0.01 and sd_far[0] > 0.4


def test_bad_observations_are_refused():
    with pytest.raises(ValueError, match="in_band_fraction"):
        RunObservation((1.0, 2.0, 20.0, 3.0), 0, 5.0, 1.5, 0.0)
    with pytest.raises(ValueError, match="gain"):
        RunObservation((-1.0, 2.0, 20.0, 3.0), 0, 5.0, 0.5, 0.0)
    with pytest.raises(ValueError, match="trust_radius"):
        SafetySettings(trust_radius=0.0)


def test_run_fractions_and_observation_of_a_recording():
    from nmes.recordings import Recording

    t = np.arange(400) * 0.005
    ref = np.full(400, 20.0)
    angle = np.where(t < 1.0, 0.0, 19.0)  # half the run out of the band, then within 1 deg
    pw = np.where(t < 0.5, 200.0, 120.0)  # a quarter at the bound of 200 us
    rec = Recording(t, ref, angle, pw)
    o = observation(rec, (1.0, 2.0, 20.0, 3.0), session_index=2, pw_upper_us=200.0)
    assert o.in_band_fraction == pytest.approx(0.5)
    assert o.pw_saturation_fraction == pytest.approx(0.25)
    assert o.rmse_deg == pytest.approx(np.sqrt(0.5 * 400 + 0.5 * 1))
    rmse, band, _ = run_fractions(ref, np.full((1, 400), np.nan), pw, 200.0)
    assert np.isnan(rmse[0]) and band[0] == 0.0


def test_model_prior_simulates_the_gains_on_the_model():
    from tests.unit.test_simulation import first_order_model

    prior = model_prior(first_order_model(), "sine", "healthy", pw0_us=100.0,
                        pw_upper_us=250.0, duration_s=10.0)
    out = prior(np.array([[1.0, 2.0, 20.0, 3.0], [3.0, 4.0, 30.0, 5.0]]))
    assert out.rmse_deg.shape == (2,) and np.all(np.isfinite(out.rmse_deg))
    assert np.all((out.in_band_fraction >= 0) & (out.in_band_fraction <= 1))


@pytest.mark.slow  # trains an ensemble
def test_an_ensemble_prior_reports_the_members_spread():
    from tests.unit.test_simulation import first_order_model

    members = [first_order_model(seed=s) for s in (0, 1, 2)]
    prior = model_prior(members, "sine", "healthy", pw0_us=100.0, pw_upper_us=250.0,
                        duration_s=10.0)
    out = prior(np.array([[1.0, 2.0, 20.0, 3.0], [3.0, 4.0, 30.0, 5.0]]))
    assert out.rmse_log_sd is not None and out.rmse_log_sd.shape == (2,)
    # the spread is the members' own: each member alone gives its RMSE, and the ensemble's
    # prior is their geometric mean with the standard deviation of their log RMSE
    gains = np.array([[1.0, 2.0, 20.0, 3.0], [3.0, 4.0, 30.0, 5.0]])
    alone = [model_prior(m, "sine", "healthy", pw0_us=100.0, pw_upper_us=250.0,
                         duration_s=10.0)(gains) for m in members]
    assert all(a.rmse_log_sd is None for a in alone)
    log_rmse = np.log([a.rmse_deg for a in alone])
    np.testing.assert_allclose(out.rmse_log_sd, log_rmse.std(axis=0), rtol=1e-9)
    np.testing.assert_allclose(out.rmse_deg, np.exp(log_rmse.mean(axis=0)), rtol=1e-9)
    assert np.all(out.rmse_log_sd > 0)  # three differently seeded members disagree
