"""The automatic rho search on the simulated patients: theta_max reached within the plan.

Issue 13: the clinic's automatic search, planned for 180 s, reached only 150/180/210 us when
rho_max was about 255 us. The search is adaptive now (:class:`nmes.protocols.RhoSearch`); these
tests run it, as the study runs it (:func:`nmes.protocols.run_rho_tests`), on both plant
families and both presets over several seeds.
"""

from __future__ import annotations

import pytest

from nmes.hill import HillKnee
from nmes.plant import THETA_MAX_DEG, Plant, VirtualKnee
from nmes.protocols import (
    DEFAULT_REST_S,
    RHO_SEARCH_MAX_STEPS,
    STEP_TEST_S,
    RhoSearch,
    StepTest,
    angle_reached_deg,
    execute,
    rho_search_plan_s,
    run_rho_tests,
)

FAMILIES = {"knee": VirtualKnee.from_preset, "hill": HillKnee.from_preset}
SEEDS = range(4)


def fresh_angle_deg(family: str, condition: str, seed: int, pw_us: float) -> float:
    """Angle reached by one 4 s step of the same individual, fresh (no test before it)."""
    knee: Plant = FAMILIES[family](condition, seed)
    return angle_reached_deg(execute(StepTest(pw_us), knee))


# SCI on the knee family in the fast tier, every other family and condition with the slow tests
@pytest.mark.parametrize(("family", "condition"), [("knee", "sci")] + [
    pytest.param(family, condition, marks=pytest.mark.slow) for family in sorted(FAMILIES)
    for condition in ("healthy", "sci") if (family, condition) != ("knee", "sci")])
@pytest.mark.slow
def test_the_search_reaches_rho_max_within_its_plan(family: str, condition: str) -> None:
    theta_max = THETA_MAX_DEG[condition]
    for seed in SEEDS:
        knee = FAMILIES[family](condition, seed)
        search = RhoSearch(condition)
        result, recordings = run_rho_tests(knee, condition, search=search)
        assert len(recordings) == len(result.points) <= RHO_SEARCH_MAX_STEPS
        angles = [a for _, a in result.points]
        reached_at = next(i for i, a in enumerate(angles) if a >= theta_max - search.tolerance_deg)
        # theta_max within 4 steps leaves the rest of the budget to refine both rho
        assert reached_at < 4, (family, condition, seed, result.points)
        assert not result.near_limit
        assert result.rho_min_us < result.rho_max_us
        # the rho found hold their angles on the same individual, fresh, within a few deg:
        # they are found on a muscle that the previous steps tired a little (as in a session)
        assert fresh_angle_deg(family, condition, seed, result.rho_min_us) == pytest.approx(
            10.0, abs=2.5), (family, condition, seed, result.points)
        assert fresh_angle_deg(family, condition, seed, result.rho_max_us) == pytest.approx(
            theta_max, abs=4.0), (family, condition, seed, result.points)
        # never far past theta_max: the rise is bounded and aims just above it
        assert max(angles) <= theta_max + 30.0


def test_the_search_never_goes_above_its_upper_bound() -> None:
    knee = VirtualKnee.from_preset("sci", 0)
    search = RhoSearch("sci", pw_upper_us=220.0)
    result, _ = run_rho_tests(knee, "sci", search=search)
    pws = [p for p, _ in result.points]
    assert max(pws) == 220.0  # the bound itself is tested once, nothing above it
    assert max(a for _, a in result.points) < THETA_MAX_DEG["sci"]
    assert search.done


def test_the_rise_follows_the_measured_slope() -> None:
    search = RhoSearch("healthy", start_us=100.0)
    search.record(100.0, 0.0)
    assert search.next_pw_us() == 100.0 + search.coarse_step_us  # the knee does not move yet
    search.record(160.0, 10.0)  # one step moved it: half way along the secant, bounded
    assert search.next_pw_us() == 160.0 + search.max_step_us
    search.record(175.0, 25.0)  # two steps moved it: slope 1 deg/us, aims 3 deg above 40
    assert search.next_pw_us() == 175.0 + 18.0
    search.record(193.0, 42.0)  # theta_max bracketed: refinement inside the brackets
    nxt = search.next_pw_us()
    assert nxt is not None and 160.0 < nxt < 193.0


def test_the_plan_holds_every_step_and_rest() -> None:
    assert rho_search_plan_s() == pytest.approx(
        RHO_SEARCH_MAX_STEPS * STEP_TEST_S + (RHO_SEARCH_MAX_STEPS - 1) * DEFAULT_REST_S + 1.0)
