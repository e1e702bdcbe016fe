"""``nmes bench clinic``'s pure parts: the run plan, the ratio and its aggregation, the study's
figure from a ``study.json``, the options; and the plant device it puts behind the bridge."""

from __future__ import annotations

import argparse
import copy
import math
from typing import Any

import pytest

from bridge.clock import SimulatedClock
from bridge.devices.loader import DeviceSpecError, load_device
from bridge.drivers import SimulatedDevice
from nmes import paper
from nmes.hill import HillKnee
from nmes_cli import bench_clinic as bc
from nmes_cli.main import build_parser


def parse(*argv: str) -> argparse.Namespace:
    args = build_parser().parse_args(["bench", "clinic", *argv])
    from nmes_cli.bench_cmd import _with_defaults

    args.target = "clinic"
    return _with_defaults(args)


# --- the plan ---------------------------------------------------------------------------------

@pytest.mark.parametrize("number", [1, 2, 3, 4, 5, 6, 7])
def test_tuned_between_the_sessions_set_and_the_next(number: int) -> None:
    plan = bc.controlled_plan(number)
    own = (number - 1) % len(paper.EMPIRICAL_GAINS) + 1
    nxt = own % len(paper.EMPIRICAL_GAINS) + 1
    assert [(r, s) for r, s, _ in plan] == [
        ("sine", "empirical"), ("sine", "tuned"), ("sine", "empirical"),
        ("step", "empirical"), ("step", "tuned"), ("step", "empirical")]
    for ref in bc.REFERENCES:
        sets = [k for r, s, k in plan if r == ref and s == "empirical"]
        assert sorted(sets) == sorted([own, nxt]) and own != nxt
    assert plan[1][2] is None and plan[4][2] is None


def test_the_empirical_order_alternates_per_reference_and_session() -> None:
    firsts = {(n, ref): next(k for r, s, k in bc.controlled_plan(n) if r == ref)
              for n in (1, 2) for ref in bc.REFERENCES}
    own1, nxt1 = bc.empirical_pair(1)
    own2, nxt2 = bc.empirical_pair(2)
    assert firsts == {(1, "sine"): own1, (1, "step"): nxt1,
                      (2, "sine"): nxt2, (2, "step"): own2}
    assert bc.empirical_pair(5) == (5, 1) and bc.empirical_pair(6) == (1, 2)


# --- the figure -------------------------------------------------------------------------------

def test_the_ratio_is_tuned_over_the_mean_empirical() -> None:
    r = bc.reference_ratio(4.0, [6.0, 10.0])
    assert r["mean_empirical_rmse_deg"] == 8.0 and r["ratio"] == 0.5
    assert r["tuned_nc"] == 0 and r["empirical_nc"] == 0


def test_nc_runs_are_counted_and_left_out() -> None:
    one = bc.reference_ratio(3.0, [None, 6.0])
    assert one["ratio"] == 0.5 and one["empirical_nc"] == 1
    tuned_nc = bc.reference_ratio(None, [5.0, 6.0])
    assert tuned_nc["ratio"] is None and tuned_nc["tuned_nc"] == 1
    both_nc = bc.reference_ratio(3.0, [None, None])
    assert both_nc["ratio"] is None and both_nc["empirical_nc"] == 2


def test_aggregate_means_every_session_and_reference() -> None:
    sessions = [{"sine": bc.reference_ratio(4.0, [8.0, 8.0]),
                 "step": bc.reference_ratio(6.0, [6.0, 6.0])},
                {"sine": bc.reference_ratio(2.0, [8.0, 8.0]),
                 "step": bc.reference_ratio(None, [5.0, None])}]
    f = bc.aggregate(sessions)
    assert f["ratios"] == 3
    assert f["mean_ratio"] == pytest.approx((0.5 + 1.0 + 0.25) / 3)
    assert f["by_reference"]["sine"]["mean_ratio"] == pytest.approx(0.375)
    assert f["by_reference"]["step"]["mean_ratio"] == pytest.approx(1.0)
    # the study's way: mean tuned RMSE over the mean empirical RMSE of all runs
    assert f["pooled"]["sine"]["ratio"] == pytest.approx(3.0 / 8.0)
    assert f["pooled"]["step"]["ratio"] == pytest.approx(6.0 / (17.0 / 3))
    assert (f["tuned_nc"], f["empirical_nc"]) == (1, 1)


def test_nothing_measured_gives_no_figure() -> None:
    f = bc.aggregate([{"sine": bc.reference_ratio(None, [None])}])
    assert f["mean_ratio"] is None and f["ratios"] == 0


def _study_session(condition: str, runs: dict[str, tuple[float | None, float | None]]
                   ) -> dict[str, Any]:
    return {"condition": condition, "runs": {
        ref: {"empirical": {"rmse_deg": e}, "tuned": {"rmse_deg": t}}
        for ref, (e, t) in runs.items()}}


def test_the_study_figure_is_the_same_ratio_of_its_sessions() -> None:
    doc = {"sessions": [_study_session("healthy", {"sine": (10.0, 5.0), "step": (4.0, 4.0)}),
                        _study_session("sci", {"sine": (8.0, 6.0), "step": (8.0, None)})]}
    every = bc.study_figure(doc)
    assert every["sessions"] == 2 and every["ratios"] == 3
    assert every["mean_ratio"] == pytest.approx((0.5 + 1.0 + 0.75) / 3)
    sci = bc.study_figure(doc, "sci")
    assert sci["sessions"] == 1 and sci["mean_ratio"] == pytest.approx(0.75)
    assert sci["tuned_nc"] == 1


def test_the_plant_rests_as_long_as_the_protocol() -> None:
    assert bc.plant_rest_scale(20.0, False) == pytest.approx(paper.REST_BETWEEN_RUNS_S / 20)
    assert bc.plant_rest_scale(paper.REST_BETWEEN_RUNS_S, False) == 1.0
    assert bc.plant_rest_scale(300.0, False) == 1.0
    assert bc.plant_rest_scale(20.0, True) == 1.0
    assert bc.plant_rest_scale(0.0, False) == paper.REST_BETWEEN_RUNS_S  # no rest: 1 s counts


# --- the options ------------------------------------------------------------------------------

def test_the_defaults_are_an_unseen_patient_two_sessions() -> None:
    args = parse()
    assert (args.plant, args.condition, args.seed) == ("hill", "sci", bc.DEFAULT_SEED)
    assert bc.DEFAULT_SEED % 100 not in range(1, 10)  # subject k of study seed N is 100 N + k
    assert (args.sessions, args.days, args.rest_s) == (2, 2.0, bc.DEFAULT_REST_S)
    assert (args.rho, args.run_s, args.study, args.wall_clock_recovery) == \
        ("auto", None, "both", False)
    bc.check_options(args)


def test_options_are_parsed() -> None:
    args = parse("--plant", "knee", "--seed", "3", "--rest-s", "10", "--sessions", "1",
                 "--rho", "steps", "--run-s", "5", "--study", "none", "--json")
    assert (args.plant, args.seed, args.rest_s, args.sessions, args.rho, args.run_s,
            args.study, args.json) == ("knee", 3, 10.0, 1, "steps", 5.0, "none", True)
    assert "--rest-s 10" in " ".join(bc._given(args))


@pytest.mark.parametrize(("argv", "says"), [
    (("--sessions", "0"), "--sessions"), (("--days", "0"), "--days"),
    (("--rest-s", "-1"), "--rest-s"), (("--run-s", "0"), "--run-s"),
    (("--timeout-s", "0"), "--timeout-s"), (("--plant", "nope"), "nope"),
    (("--plant", "no_such_module_x:f"), "no_such_module_x"),
])
def test_bad_options_are_refused_by_name(argv: tuple[str, ...], says: str) -> None:
    with pytest.raises(ValueError, match=says):
        bc.check_options(parse(*argv))


def test_the_table_says_the_rest_and_the_figure() -> None:
    ratio = bc.reference_ratio(4.0, [8.0, None])
    session = {"number": 1, "by_reference": {"sine": ratio, "step": ratio},
               "runs": [{"reference": ref, "gains_source": "empirical", "empirical_set": k}
                        for ref in bc.REFERENCES for k in (1, 2)],
               "rho": {"rho_min_us": 190, "rho_max_us": 250}, "pw_upper_us": 308.0,
               "picked": {"sine": {"index": 0, "kind": "model"}}, "elapsed_s": 10.0}
    result = {"patient": "p", "rest_s": 20.0, "plant_rest_scale": 9.0, "plant_rest_note": "n",
              "days": 2.0, "days_note": "d", "sessions": [session],
              "figure": bc.aggregate([session["by_reference"]]),
              "timing": {"missed_deadlines": 3, "ticks": 6000, "runs": 2, "flagged": 0,
                         "worst_fraction": 0.0005},
              "rest_409": 0, "rest_waited_s": 40.0, "elapsed_s": 100.0, "study": None}
    text = bc.table(result)
    assert "rest between runs 20 s" in text and "x9" in text
    assert "tuned / empirical over 2 session-references: 0.50" in text
    assert "NC (E2)" in text and "missed ticks: 3 of 6000" in text
    assert "tuned / empirical <= 0.8: met" in text
    result["minus_study"], result["minus_study_what"] = 0.15, "the same individual"
    assert "by more than 0.1: not met" in bc.table(result)


# --- the plant device -------------------------------------------------------------------------

def test_the_plant_device_is_the_individual_days_later() -> None:
    clock = SimulatedClock()
    device = load_device("bridge.devices.plant:plant_device",
                         {"plant": "hill", "condition": "sci", "seed": "57",
                          "later_sessions": "1", "days": "2"}, clock)
    sim = device.stimulator
    assert isinstance(sim, SimulatedDevice)
    expected = HillKnee.from_preset("sci", 57)
    fresh = copy.deepcopy(expected)
    expected.next_session(2.0)
    assert sim.knee.params == expected.params
    assert sim.knee.params != fresh.params  # the day moved the individual on
    assert sim.current_ma == expected.params.current_ma


@pytest.mark.parametrize("options", [{"plant": "nope"}, {"days": "0"},
                                     {"later_sessions": "-1"}, {"rest_scale": "0"},
                                     {"seed": "x"}])
def test_the_plant_device_refuses_bad_options(options: dict[str, str]) -> None:
    with pytest.raises(DeviceSpecError):
        load_device("bridge.devices.plant:plant_device", options, SimulatedClock())


class RecordingPlant:
    """A plant that records how long it was told to rest."""

    condition = "sci"
    pw_us = 0.0

    def __init__(self) -> None:
        self.rested: list[float] = []
        self.advanced: list[float] = []

    def read_angle_deg(self) -> float:
        return 0.0

    def set_pw(self, pw_us: float) -> None:
        self.pw_us = float(pw_us)

    def advance(self, dt_s: float) -> None:
        self.advanced.append(dt_s)

    def rest(self, duration_s: float) -> None:
        self.rested.append(duration_s)

    def stop(self) -> None:
        self.pw_us = 0.0

    def next_session(self, days: float = 2.0) -> None: ...

    def set_current_ma(self, current_ma: float) -> None: ...


def test_an_idle_gap_rests_the_plant_rest_scale_times_as_long() -> None:
    clock = SimulatedClock()
    plant = RecordingPlant()
    sim = SimulatedDevice(plant, clock, rest_scale=9.0)  # type: ignore[arg-type]
    assert math.isnan(sim.current_ma)  # a plant without params says nothing of its current
    sim.set_current_ma(50.0)
    assert sim.current_ma == 50.0
    clock.advance(20.0)
    sim.read_angle_deg()
    assert plant.rested == [pytest.approx(180.0)]
    sim.set_pw_us(200.0)
    clock.advance(0.005)  # within a run: the plant's own time
    sim.read_angle_deg()
    assert plant.advanced == [pytest.approx(0.005)]
    with pytest.raises(ValueError, match="rest_scale"):
        SimulatedDevice(plant, clock, rest_scale=math.inf)  # type: ignore[arg-type]
