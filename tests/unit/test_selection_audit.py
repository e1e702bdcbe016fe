"""tools/selection_audit.py's report: its rules score each session's choice on the plant's
answers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

from tests.support import REPO_ROOT


def _audit() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "selection_audit", REPO_ROOT / "tools" / "selection_audit.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_report_scores_each_rule_on_the_plants_answers(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    far = [4.5, 6.5, 60.0, 7.5]  # far from the incumbent: the distance rules refuse it
    capture = {
        "runs": [
            {"key": "H1|0|sine", "gain_set": "empirical", "rmse": 6.0},
            {"key": "H1|0|sine", "gain_set": "tuned", "rmse": 4.0},
            {"key": "H1|1|sine", "gain_set": "empirical", "rmse": 6.0},
            {"key": "H1|1|sine", "gain_set": "tuned", "rmse": 5.0},
        ],
        "H1|1|sine": {
            "first": False, "incumbent": [1.0, 2.0, 30.0, 5.0], "recorded_rmse_deg": 3.0,
            "inc_model": 3.5,  # the models' error on the incumbent: 0.5 deg
            "kept": False,
            "cands": [{"gains": far, "rmse": 2.0, "cost": 2.0, "tracks": True},
                      {"gains": [1.1, 2.0, 30.0, 5.0], "rmse": 3.4, "cost": 3.4,
                       "tracks": True}],
            "true": [3.0, 5.0, 2.5],  # incumbent, far candidate, near candidate
        },
    }
    path = tmp_path / "capture.json"
    path.write_text(json.dumps(capture))
    _audit().report([str(path)])
    sine = capsys.readouterr().out.split("\nstep:")[0]  # the capture holds sine runs only
    lines = {line.split("  ")[1].strip(): line for line in sine.splitlines()
             if line.startswith("  ") and "deg, NC" in line}
    # mean over the first session's tuned run (4.0) and the chosen one, / empirical 6.0
    assert "0.583" in lines["incumbent always"]                     # (4 + 3) / 2 / 6
    assert "0.750" in lines["tuner always"]                          # (4 + 5) / 2 / 6
    assert "0.750" in lines["current rule (margin = model error)"]  # 2.0 + 0.5 < 3.5: wins
    assert "0.542" in lines["best on the plant (ceiling)"]          # (4 + 2.5) / 2 / 6
    # 4 deg per unit of distance: the far candidate (0.81 widths of alpha1's range away) pays
    # 3.3 deg more, the near one 0.1 deg: neither beats the incumbent's 3.5 deg
    assert "0.583" in lines["margin + 4 deg per unit distance"]
