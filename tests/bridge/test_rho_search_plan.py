"""The bridge's automatic rho search fits its plan and says what its rests are for.

The plan is as long as the backend plans it (:func:`nmes.protocols.rho_search_plan_s`, default
rest); the run must end by itself (``completed``, not ``duration_limit``) with rho_max found,
on both plant families and both presets (issue 13: it used to reach 210 us of about 255 us).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.drivers import SimulatedDevice
from nmes.hill import HillKnee
from nmes.plant import CALIBRATION_CURRENT_MA, THETA_MAX_DEG, VirtualKnee
from nmes.protocols import DEFAULT_REST_S, rho_search_plan_s
from tests.bridge.rig import Rig, controlled_plan

FAMILIES = {"knee": VirtualKnee.from_preset, "hill": HillKnee.from_preset}


def auto_plan(condition: str) -> dict[str, object]:
    return controlled_plan(reference=None, gains=None, pw0_us=None, ts_s=0.02, kind="rho_test",
                           mode="auto", condition=condition, pw_upper_us=400.0,
                           theta_max_deg=THETA_MAX_DEG[condition],
                           current_ma=CALIBRATION_CURRENT_MA[condition],
                           duration_s=rho_search_plan_s())


# SCI on the knee family in the fast tier, every other family and condition with the slow
# tests (tests/unit/test_rho_search.py runs the search itself on all of them, fast)
@pytest.mark.parametrize(("family", "condition"), [("knee", "sci")] + [
    pytest.param(family, condition, marks=pytest.mark.slow) for family in sorted(FAMILIES)
    for condition in ("healthy", "sci") if (family, condition) != ("knee", "sci")])
@pytest.mark.slow
@pytest.mark.parametrize("seed", [3])
def test_the_automatic_search_finds_rho_max_within_its_plan(
        tmp_path: Path, family: str, condition: str, seed: int) -> None:
    rig = Rig(tmp_path, condition=condition, seed=seed)
    rig.sim = SimulatedDevice(FAMILIES[family](condition, seed), rig.clock)
    outcome, _ = rig.run(auto_plan(condition))
    result = outcome.rho_result
    assert outcome.status == "completed", (outcome.stop_cause, result)
    assert result is not None and result["rho_min_us"] is not None
    assert result["rho_max_us"] is not None, result  # theta_max reached within the plan
    assert result["rho_min_us"] < result["rho_max_us"]
    assert not result["advise_raise_current"]


@pytest.mark.slow
def test_each_rest_counts_down_and_names_the_next_step(tmp_path: Path) -> None:
    rig = Rig(tmp_path, condition="sci", seed=1)
    outcome, _ = rig.run(auto_plan("sci"))
    chunks = rig.journal.chunks_of(1)
    step = [x for c in chunks for x in c["extra"]["step"]]
    left = [x for c in chunks for x in c["extra"]["rest_left_s"]]
    nxt = [x for c in chunks for x in c["extra"]["next_pw_us"]]
    pw = rig.samples()["pw_us"]
    assert outcome.rho_result is not None
    steps = [s["pw_us"] for s in outcome.rho_result["steps"]]
    rests = 0
    for k in range(1, len(step)):
        if step[k] == 0 and step[k - 1] > 0:  # a rest begins
            rests += 1
            assert left[k] == pytest.approx(DEFAULT_REST_S, abs=0.05)
            assert nxt[k] == steps[int(step[k - 1])]  # the PW the next step then delivers
        if step[k] == 0 and left[k] > 0:
            assert pw[k] == 0.0
            assert left[k] < left[k - 1] or step[k - 1] > 0  # counts down
        if step[k] > 0:
            assert left[k] == 0.0 and nxt[k] == 0.0
    assert rests == len(steps) - 1  # no rest after the last step
