"""Any plant: the executor, the pipeline and the study run on a plant written here, apart from
the project's knees, through the :class:`nmes.plant.Plant` protocol."""

from __future__ import annotations

import contextlib
import io
import json
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from nmes.plant import Plant, VirtualKnee
from nmes.plant_families import build_plant, plant_factory
from nmes.protocols import run_rho_tests
from nmes.study import SubjectSpec, cohort, run_study, session_summary, tables, write_study
from tests.unit.test_study import TINY_OPTIONS

PLANT_SOURCE = textwrap.dedent('''
    """A first-order knee: a dead zone, a linear gain, a lag, fatigue and sensor noise."""
    import math

    import numpy as np


    class LagKnee:
        def __init__(self, condition, seed):
            self.condition = condition
            self._rng = np.random.default_rng(seed)
            self._threshold_us = (170.0 if condition == "sci" else 100.0) + seed % 7
            self._gain_deg_per_us = 0.5 if condition == "sci" else 1.0
            self._tau_s = 0.3
            self._theta = 0.0
            self._pw = 0.0
            self._mu = 1.0
            self.current_ma = 80.0
            self.days = 0.0

        @property
        def pw_us(self):
            return self._pw

        def read_angle_deg(self):
            return self._theta + float(self._rng.normal(0.0, 0.2))

        def set_pw(self, pw_us):
            pw = float(pw_us)
            self._pw = min(pw, 400.0) if pw >= 0.0 else 0.0

        def advance(self, dt_s):
            drive = self._gain_deg_per_us * max(self._pw - self._threshold_us, 0.0) * self._mu
            k = 1.0 - math.exp(-dt_s / self._tau_s)
            self._theta += (drive - self._theta) * k
            self._mu = max(0.5, self._mu - 0.001 * dt_s * (self._pw > self._threshold_us))

        def rest(self, duration_s):
            self.stop()
            self._theta = 0.0
            self._mu = 1.0 - (1.0 - self._mu) * math.exp(-duration_s / 60.0)

        def stop(self):
            self._pw = 0.0

        def next_session(self, days=2.0):
            self.days += days
            self._mu = 1.0

        def set_current_ma(self, current_ma):
            self.current_ma = float(current_ma)


    def make(condition, seed):
        return LagKnee(condition, seed)


    def not_a_plant(condition, seed):
        return object()
''')


@pytest.fixture
def plant_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """The module above, importable as ``lagknee_<id>`` (written into tmp_path)."""
    name = f"lagknee_{abs(hash(tmp_path)) % 10**8}"
    (tmp_path / f"{name}.py").write_text(PLANT_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


def test_both_families_and_a_foreign_plant_satisfy_the_protocol(plant_module: str) -> None:
    assert isinstance(VirtualKnee.from_preset("healthy", 1), Plant)
    assert isinstance(build_plant("knee", "sci", 2), Plant)
    assert isinstance(build_plant(f"{plant_module}:make", "healthy", 3), Plant)
    with pytest.raises(ValueError, match="lacks the members"):
        build_plant(f"{plant_module}:not_a_plant", "healthy", 3)
    with pytest.raises(ValueError, match="no callable 'nothing'"):
        plant_factory(f"{plant_module}:nothing")
    with pytest.raises(ValueError, match="cannot import"):
        plant_factory("no_such_module_here:make")
    with pytest.raises(ValueError, match="MODULE:FACTORY"):
        plant_factory("elephant")


def test_rho_tests_run_on_a_foreign_plant(plant_module: str) -> None:
    plant = build_plant(f"{plant_module}:make", "healthy", 0)
    rho, recordings = run_rho_tests(plant, "healthy")
    # dead zone 100 us and 1 deg/us: 10 deg at 110 us, 40 deg at 140 us (less a little fatigue)
    assert rho.rho_min_us == pytest.approx(110.0, abs=3.0)
    assert rho.rho_max_us == pytest.approx(140.0, abs=4.0)
    assert recordings


@pytest.mark.slow  # a quick study on a foreign plant; the protocol and rho tests on it stay fast
def test_the_quick_cohort_runs_on_a_plant_written_here(plant_module: str) -> None:
    subjects = cohort(0, quick=True)
    study = run_study(subjects, workers=1, options=TINY_OPTIONS, plant=f"{plant_module}:make")
    assert {n: len(s) for n, s in study.results.items()} == {"H1": 2, "P1": 1}
    sessions = [session_summary(o) for outs in study.results.values() for o in outs]
    head = tables.headline(sessions)
    for ref in ("sine", "step"):
        assert head[ref]["tuned"]["runs"] == 3 and head[ref]["empirical"]["runs"] == 3
        assert "ratio_tuned_to_empirical" in head[ref]
    # the dead zone of the plant, not the VirtualKnee's, sets rho_min
    assert study.results["H1"][0].rho.rho_min_us == pytest.approx(111.0, abs=3.0)


@pytest.mark.slow
def test_every_headline_key_is_filled_for_a_plant_written_here(plant_module: str,
                                                               tmp_path: Path) -> None:
    """Issue 25: study.json's headline keys, ceiling included, for a family never seen."""
    options = replace(TINY_OPTIONS, ceiling=True, ceiling_runs=8, compare_current_only=False)
    study = run_study([SubjectSpec("H1", "healthy", 2, 1), SubjectSpec("P1", "sci", 1, 8)],
                      workers=1, options=options, plant=f"{plant_module}:make")
    paths = write_study(study.results, tmp_path, {"title": "foreign plant"})
    head = json.loads(paths["json"].read_text())["headline"]
    for ref in ("sine", "step"):
        for key in tables.HEADLINE_KEYS:
            assert tables.headline_value(head[ref], key) is not None, (ref, key)
        assert head[ref]["ratio_tuned_to_ceiling"] >= 1.0  # the tuned gains are in the pool
        assert head[ref]["nc"]["runs"] == 3
    assert "The yardstick" in paths["html"].read_text()


@pytest.mark.slow
def test_oracle_and_ranking_check_run_on_a_plant_written_here(plant_module: str) -> None:
    """Both run on deep copies of the plant: any deep-copyable plant will do."""
    options = replace(TINY_OPTIONS, plant_oracle=True, ranking_sets=3)
    study = run_study([SubjectSpec("P1", "sci", 1, 8)], workers=1, options=options,
                      plant=f"{plant_module}:make")
    head = tables.headline([session_summary(o) for o in study.results["P1"]])
    for ref in ("sine", "step"):
        assert head[ref]["plant_oracle"]["runs"] == 1
        assert head[ref]["ratio_tuned_to_oracle"] is not None
        assert head[ref]["prediction"]["tunings_checked"] == 1


@pytest.mark.slow
def test_nmes_study_quick_with_plant_module_factory(plant_module: str, tmp_path: Path) -> None:
    from nmes_cli.main import main

    out = tmp_path / "out"
    # what is checked is the command's --plant path to study.json; the method on this plant is
    # the quick-cohort test's above, so the lightest study the command offers will do (one
    # model, no current-only comparison, no ranking check: 8.4 min of this test's 8.5 under a
    # load of 20 were the full-size study's)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["study", "--quick", "--workers", "1", "--plant", f"{plant_module}:make",
                     "--members", "1", "--no-compare", "--ranking-sets", "0",
                     "--out", str(out)]) == 0
    doc = json.loads((out / "study.json").read_text())
    assert doc["meta"]["plant"] == f"{plant_module}:make"
    assert [(s["subject"], s["label"]) for s in doc["sessions"]] == [
        ("H1", "i"), ("H1", "ii"), ("P1", "i")]
    for ref in ("sine", "step"):
        d = doc["headline"][ref]
        assert d["ratio_tuned_to_empirical"] is not None
        assert {"nc", "runs"} <= set(d["tuned"]) and {"nc", "runs"} <= set(d["empirical"])


def test_nmes_study_refuses_a_bad_factory_before_simulating(
        plant_module: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from nmes_cli.main import main

    assert main(["study", "--quick", "--plant", f"{plant_module}:not_a_plant",
                 "--out", str(tmp_path)]) == 2
    assert "lacks the members" in capsys.readouterr().err
    assert not (tmp_path / "study.json").exists()
