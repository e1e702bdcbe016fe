"""The study's closed-loop prediction check: ranking of gain sets on the model vs the plant."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nmes.hill import HillKnee
from nmes.metrics import ranks, spearman_corr
from nmes.study import session_summary, simulate_session, tables
from tests.unit.test_study import TINY_OPTIONS


def test_spearman_with_ties() -> None:
    np.testing.assert_array_equal(ranks([3.0, 1.0, 2.0, 2.0, 5.0]), [4, 1, 2.5, 2.5, 5])
    assert spearman_corr([1, 2, 3, 4], [10, 20, 30, 45]) == pytest.approx(1.0)
    assert spearman_corr([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman_corr([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]) == pytest.approx(0.8)
    assert np.isnan(spearman_corr([1, 2, 3], [7, 7, 7]))


@pytest.mark.slow  # a study session with the ranking check on plant copies
def test_ranking_check_runs_on_copies_and_is_reported() -> None:
    options = replace(TINY_OPTIONS, ranking_sets=4)
    checked = simulate_session(HillKnee.from_preset("sci", 5), subject="P9", session_index=0,
                               seed=5, options=options)
    plain = simulate_session(HillKnee.from_preset("sci", 5), subject="P9", session_index=0,
                             seed=5, options=TINY_OPTIONS)
    assert plain.ranking is None and checked.ranking is not None
    assert set(checked.ranking) == {"sine", "step"}
    finite_rankings = 0
    for ref, check in checked.ranking.items():
        np.testing.assert_array_equal(checked.run(ref, "tuned").recording.angle_deg,
                                      plain.run(ref, "tuned").recording.angle_deg)
        assert check.gains.shape == (4, 4)
        assert np.all(checked.tuning[ref].box.contains(check.gains))
        assert np.all(np.isfinite(check.plant_cost)) and np.all(check.plant_cost > 0)
        assert check.spearman == pytest.approx(spearman_corr(check.model_cost, check.plant_cost),
                                               nan_ok=True)
        # the model's own RMSE ranking: the members' mean RMSE against each copy's RMSE
        assert np.all(check.plant_rmse_deg > 0) and np.all(check.plant_rmse_deg <= check.plant_cost)
        # the RMSE ranking is over the sets where no member diverged (NaN with fewer than 2)
        ok = np.isfinite(check.model_rmse_deg)
        expected = (spearman_corr(check.model_rmse_deg[ok], check.plant_rmse_deg[ok])
                    if ok.sum() >= 2 else float("nan"))
        assert check.spearman_rmse == pytest.approx(expected, nan_ok=True)
        finite_rankings += int(ok.sum() >= 2)
    assert finite_rankings >= 1  # the branch that ranks is taken at least once
    summary = session_summary(checked)
    assert summary["ranking"]["step"]["n"] == 4
    tuned = summary["runs"]["sine"]["tuned"]
    # the model's simulated RMSE against the recorded run's (both in the summary)
    assert tuned["sim_vs_real_rmse_deg"] is not None
    real = checked.run("sine", "tuned").recording
    real_rmse_deg = float(np.sqrt(np.mean((real.angle_deg - real.ref_deg) ** 2)))
    assert tuned["abs_rmse_error_deg"] == pytest.approx(
        abs(tuned["simulated_rmse_deg"] - real_rmse_deg))
    head = tables.headline([summary])
    assert head["sine"]["prediction"]["tunings_checked"] == 1
    assert head["sine"]["prediction"]["median_spearman"] == summary["ranking"]["sine"]["spearman"]
    assert (head["sine"]["prediction"]["median_spearman_rmse"]
            == summary["ranking"]["sine"]["spearman_rmse"])
    assert summary["ranking"]["sine"]["sets"][0]["plant_rmse_deg"] > 0
