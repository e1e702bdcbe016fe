"""``nmes bench clinic`` end to end, tiny: two sessions of the unseen patient with single rho
steps, 6 s identification and 4 s controlled runs, a 2 s rest (a check of the harness, not
the figure; a few minutes in real time)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from nmes.protocols import session_pw_upper_us
from tests.unit.test_bench_clinic import parse

pytestmark = pytest.mark.slow


def test_a_tiny_pass_walks_two_sessions_and_leaves_nothing() -> None:
    from nmes_cli import bench_clinic as bc

    args = parse("--rho", "steps", "--run-s", "4", "--identification-s", "6",
                 "--rest-s", "2", "--study", "none", "--json")
    result = bc.run(args)

    assert len(result["sessions"]) == 2
    first, second = result["sessions"]
    assert first["identification"] is not None and second["identification"] is None
    for s in result["sessions"]:
        # the platform's default bound: POST /rho was sent without pw_upper_us
        assert s["pw_upper_us"] == session_pw_upper_us(s["rho"]["rho_max_us"])
        assert s["pw_upper_us"] == s["suggested_pw_upper_us"]
        assert [(r["reference"], r["gains_source"], r["empirical_set"]) for r in s["runs"]] \
            == bc.controlled_plan(s["number"])
        assert all(r["status"] in bc.FINISHED for r in s["runs"])
        for ref in bc.REFERENCES:
            tuned = next(r for r in s["runs"]
                         if r["reference"] == ref and r["gains_source"] == "tuned")
            pick = s["picked"][ref]
            assert tuned["gains"] == pytest.approx(pick["gains"])  # the recommended candidate
            # tuned for today's values (the re-tune of a later session's prepared gains)
            assert pick["tuned_for"] == {"pw0_us": s["rho"]["rho_min_us"],
                                         "pw_upper_us": s["pw_upper_us"]}
            assert tuned["pw0_us"] == s["rho"]["rho_min_us"]
        assert all(j["state"] == "succeeded" for j in s["jobs"])
    if (second["rho"]["rho_min_us"], second["pw_upper_us"]) != \
            (first["rho"]["rho_min_us"], first["pw_upper_us"]):
        assert any(j["kind"] == "tune_gains" for j in second["jobs"]), second["jobs"]
    assert result["figure"]["ratios"] + sum(
        s["by_reference"][ref]["ratio"] is None for s in result["sessions"]
        for ref in bc.REFERENCES) == 4
    assert "tuned / empirical" in bc.table(result)
    # nothing left: the temporary directory and every process
    assert not Path(result["tmp_dir"]).exists()
    assert len(result["pids"]) == 4  # server, worker, one bridge per session
    for pid in result["pids"]:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
