"""The tuner's trust region (nmes.trust, nmes.tuning.trust_region)."""

from __future__ import annotations

import numpy as np
import pytest

from nmes.bayes import RunObservation
from nmes.bayes.platform import StoredRun
from nmes.recordings import Recording
from nmes.trust import (
    TRUST_ANCHORS,
    best_safe_run,
    stored_evidence,
    stored_runs_box,
    trust_centres,
    tuning_box,
)
from nmes.tuning import SPEC_BOX, TRUST_RADIUS, trust_region


def obs(gains: tuple[float, float, float, float], rmse_deg: float, *, in_band: float = 0.8,
        saturation: float = 0.0, patient: str = "") -> RunObservation:
    return RunObservation(gains, 0, rmse_deg, in_band, saturation, patient)


def test_region_is_the_radius_around_each_centre_clipped_to_spec_box() -> None:
    box = trust_region([(2.0, 3.0, 40.0, 4.0)], radius=0.2)
    expected_lo = np.array([2.0, 3.0, 40.0, 4.0]) - 0.2 * SPEC_BOX.width
    np.testing.assert_allclose(box.lo, np.maximum(expected_lo, SPEC_BOX.lo))
    np.testing.assert_allclose(box.hi, np.array([2.0, 3.0, 40.0, 4.0]) + 0.2 * SPEC_BOX.width)
    # two centres: the smallest box holding both balls
    two = trust_region([(1.0, 2.0, 30.0, 5.0), (4.0, 6.0, 70.0, 2.0)], radius=0.2)
    np.testing.assert_allclose(two.lo, np.maximum(
        np.array([1.0, 2.0, 30.0, 2.0]) - 0.2 * SPEC_BOX.width, SPEC_BOX.lo))
    np.testing.assert_allclose(two.hi, np.minimum(
        np.array([4.0, 6.0, 70.0, 5.0]) + 0.2 * SPEC_BOX.width, SPEC_BOX.hi))


def test_a_centre_outside_spec_box_still_gives_a_valid_box() -> None:
    box = trust_region([(9.0, 9.0, 200.0, 20.0)])
    assert np.all(box.hi > box.lo) and np.all(box.lo >= SPEC_BOX.lo)


@pytest.mark.parametrize("centres, radius, match", [
    ([], 0.2, "at least one centre"),
    ([(1.0, 2.0, 30.0)], 0.2, "at least one centre"),
    ([(1.0, -2.0, 30.0, 5.0)], 0.2, "finite positive"),
    ([(1.0, float("nan"), 30.0, 5.0)], 0.2, "finite positive"),
    ([(1.0, 2.0, 30.0, 5.0)], 0.0, "radius"),
    ([(1.0, 2.0, 30.0, 5.0)], 1.5, "radius"),
])
def test_bad_regions_are_refused(centres: list[tuple[float, ...]], radius: float,
                                 match: str) -> None:
    with pytest.raises(ValueError, match=match):
        trust_region(centres, radius=radius)


def test_first_session_region_holds_the_conservative_anchors_and_not_spec_corners() -> None:
    box = tuning_box()
    assert np.all(box.contains(np.array(TRUST_ANCHORS)))
    assert not box.contains(SPEC_BOX.hi)[0]  # the corner where models were exploited
    assert box == trust_region(TRUST_ANCHORS, radius=TRUST_RADIUS)


def test_the_best_safe_run_moves_the_region_unsafe_and_other_patients_runs_do_not() -> None:
    best = (3.5, 4.5, 45.0, 2.0)
    evidence = [
        obs((2.5, 3.0, 35.0, 3.0), 6.0),
        obs(best, 3.0),
        obs((4.9, 6.9, 79.0, 7.9), 1.0, in_band=0.05),        # lost tracking: unsafe
        obs((4.8, 6.8, 78.0, 7.8), 1.0, saturation=0.9),      # rode the PW bound: unsafe
        obs((4.7, 6.7, 77.0, 7.7), 0.5, patient="another"),   # population evidence
    ]
    assert trust_centres(evidence) == [*TRUST_ANCHORS, best]
    incumbent = best_safe_run(evidence)  # what the tuner must beat (nmes.tuning.keep_incumbent)
    assert incumbent is not None and incumbent.gains == best and incumbent.rmse_deg == 3.0
    assert best_safe_run(evidence[2:]) is None and best_safe_run() is None
    box = tuning_box(evidence)
    assert box.contains(np.array([best]))[0]
    assert box.hi[0] > tuning_box().hi[0] and box.hi[2] > tuning_box().hi[2]
    assert not box.contains(np.array([(4.9, 6.9, 79.0, 7.9)]))[0]



def _stored(gains: tuple[float, float, float, float], *, reference: str = "step",
            offset_deg: float = 1.0, complete: bool = True, stop_cause: str | None = None,
            patient: str = "") -> StoredRun:
    t = np.arange(0.0, 10.0, 0.005)
    ref = np.full_like(t, 20.0)
    rec = Recording(t_s=t, ref_deg=ref, angle_deg=ref - offset_deg, pw_us=np.full_like(t, 150.0))
    return StoredRun(rec, reference, gains, 0, 300.0, 10.0, complete, stop_cause, "tuned",
                     patient)


def test_the_clinics_stored_runs_move_the_region_as_the_studys_observations_do() -> None:
    best, worse = (3.0, 4.0, 50.0, 2.0), (2.5, 3.0, 35.0, 3.0)
    runs = [_stored(worse, offset_deg=3.0), _stored(best, offset_deg=1.0),
            _stored((4.9, 6.9, 79.0, 7.9), offset_deg=0.5, reference="sine"),   # other reference
            _stored((4.8, 6.8, 78.0, 7.8), offset_deg=0.1, complete=False,
                    stop_cause="clinician"),                                    # not evidence
            _stored((4.7, 6.7, 77.0, 7.7), offset_deg=0.1, patient="p9")]      # population
    assert stored_runs_box(runs, "step") == trust_region([*TRUST_ANCHORS, best])
    assert [o.gains for o in stored_evidence(runs, "step")] == [worse, best]
    incumbent = best_safe_run(stored_evidence(runs, "step"))
    assert incumbent is not None and incumbent.gains == best
    assert stored_runs_box([], "step") == tuning_box()
