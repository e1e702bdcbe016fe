"""Import of the study's recordings; export as zip and FHIR."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import pytest

from nmes.metrics import run_metrics
from nmes.recordings import parse_csv, read_csv
from tests.api.world import World


def import_file(world: World, path: Path, role: str = "tuned") -> Any:
    r = world.client("clinician").post(
        f"/api/v1/patients/{world.ids['patient']}/import",
        json={"csv": path.read_text(), "name": path.name, "role": role})
    assert r.status_code == 201, r.text
    return r.json()


def test_import_real_recording_computes_the_papers_metrics(
        world: World, recordings_dir: Path, recordings_index: list[dict[str, Any]]) -> None:
    entry = next(e for e in recordings_index if e["tuning"] == "iga")
    path = recordings_dir / entry["file"]
    run = import_file(world, path)
    rec = read_csv(path)
    expected = run_metrics(entry["trajectory"], rec.t_s, rec.ref_deg, rec.angle_deg)
    assert run["kind"] == "imported" and run["reference"] == entry["trajectory"]
    assert run["n_samples"] == len(rec)
    # stored as float32: the metrics agree to well below the paper's precision
    assert run["metrics"]["rmse_deg"] == pytest.approx(expected.rmse_deg, abs=1e-3)
    assert run["metrics"]["rmse_deg"] == pytest.approx(entry["rmse_recomputed_deg"], abs=0.01)
    train = world.client("clinician").get(
        f"/api/v1/patients/{world.ids['patient']}/training-runs").json()
    assert [t["id"] for t in train] == [run["id"]]


@pytest.mark.slow
def test_empirical_import_is_not_training_data(world: World, recordings_dir: Path) -> None:
    import_file(world, next(recordings_dir.glob("*_empirical.csv")), role="empirical")
    train = world.client("clinician").get(
        f"/api/v1/patients/{world.ids['patient']}/training-runs").json()
    assert train == []


@pytest.mark.parametrize(("text", "message"), [
    ("t_s,ref_deg,angle_deg\n0,1,2\n", "missing column"),
    ("t_s,ref_deg,angle_deg,pw_us\n0,1,2,3\n0,1,2,3\n", "line 3"),
    ("t_s,ref_deg,angle_deg,pw_us\n0,1,x,3\n", "not a number"),
    ("t_s,ref_deg,angle_deg,pw_us\n" + "".join(f"{k * 0.01:.2f},1,2,{900 if k == 7 else 3}\n"
                                             for k in range(300)), "line 9: pw_us=900"),
])
def test_bad_csv_is_rejected_with_the_line(world: World, text: str, message: str) -> None:
    clin = world.client("clinician")
    r = clin.post(f"/api/v1/patients/{world.ids['patient']}/import",
                  json={"csv": text, "name": "bad.csv", "role": "tuned"})
    assert r.status_code == 422 and message in r.json()["detail"]
    assert clin.get(f"/api/v1/patients/{world.ids['patient']}/training-runs").json() == []


@pytest.mark.slow
def test_export_zip_round_trips_the_recordings(world: World, recordings_dir: Path) -> None:
    path = sorted(recordings_dir.glob("*.csv"))[0]
    run = import_file(world, path)
    r = world.client("clinician").get(f"/api/v1/patients/{world.ids['patient']}/export.zip")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    zf = zipfile.ZipFile(io.BytesIO(r.content))
    meta = json.loads(zf.read("patient.json"))
    assert meta["patient"]["code"] == "H1" and run["id"] in [x["id"] for x in meta["runs"]]
    back = parse_csv(zf.read(f"runs/run-{run['id']}.csv").decode())
    original = read_csv(path)
    assert len(back) == len(original)
    assert abs(back.angle_deg - original.angle_deg).max() < 1e-4


def test_fhir_bundle(world: World, recordings_dir: Path) -> None:
    from fhir.resources.R4B.bundle import Bundle

    run = import_file(world, sorted(recordings_dir.glob("*.csv"))[0])
    r = world.client("clinician").get(f"/api/v1/patients/{world.ids['patient']}/export/fhir")
    assert r.status_code == 200
    body = r.json()
    Bundle.model_validate(body)  # valid FHIR
    kinds = [e["resource"]["resourceType"] for e in body["entry"]]
    assert kinds[0] == "Patient" and kinds.count("Observation") == 1
    obs = body["entry"][-1]["resource"]
    assert obs["id"] == f"run-{run['id']}"
    angle = obs["component"][0]["valueSampledData"]
    assert len(angle["data"].split()) == run["n_samples"]
