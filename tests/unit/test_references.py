"""References of SPEC section 6."""

from __future__ import annotations

import numpy as np
import pytest

from nmes.references import reference_deg, run_duration_s, sine_deg, step_deg, time_grid_s


def test_sine_spans_10_to_40_deg_with_a_10s_period() -> None:
    t = time_grid_s(20.0, 0.005)
    y = sine_deg(t)
    assert y[0] == pytest.approx(10.0)
    assert y.max() == pytest.approx(40.0, abs=1e-6) and y.min() == pytest.approx(10.0)
    np.testing.assert_allclose(sine_deg(t + 10.0), y, atol=1e-9)


def test_step_is_at_target_from_the_first_sample() -> None:
    t = time_grid_s(1.0, 0.005)
    assert step_deg(t, "healthy")[0] == 40.0
    assert np.all(reference_deg("step", t, "sci") == 30.0)


def test_durations_and_grid() -> None:
    assert run_duration_s("healthy") == 60.0 and run_duration_s("sci") == 30.0
    t = time_grid_s(60.0, 0.005)
    assert t.size == 12000 and t[-1] == pytest.approx(59.995)


def test_unknown_names_raise() -> None:
    with pytest.raises(ValueError):
        reference_deg("ramp", [0.0])
    with pytest.raises(ValueError):
        run_duration_s("elderly")
