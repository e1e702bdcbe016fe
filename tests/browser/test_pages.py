"""Server-side tests of the HTML pages (no browser): access, wizard order, content."""

from __future__ import annotations

import math
import re
from html.parser import HTMLParser
from zoneinfo import ZoneInfo

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.models import Job, Run, TherapySession
from backend.services import modeling, runs, sessions
from backend.services.pages import rho_hints, suggest_rho
from nmes import paper
from tests.api.world import World


def test_anonymous_page_shows_the_login_form_with_401(world: World) -> None:
    r = world.client("anon").get(f"/patients/{world.ids['patient']}")
    assert r.status_code == 401
    assert 'id="login-form"' in r.text
    assert f'data-next="/patients/{world.ids["patient"]}"' in r.text


def test_clinician_of_another_clinic_gets_403_in_words(world: World) -> None:
    other = world.client("other_clinician")
    for path in (f"/patients/{world.ids['patient']}",
                 f"/patients/{world.ids['patient']}/history",
                 f"/sessions/{world.ids['session']}/rho"):
        r = other.get(path)
        assert r.status_code == 403, path
        assert "belongs to another clinic" in r.text
        assert "text/html" in r.headers["content-type"]


def test_a_bad_query_gets_422_in_words_and_a_bad_path_404(world: World) -> None:
    clinician, admin = world.client("clinician"), world.client("admin")
    long_search = clinician.get("/patients", params={"q": "x" * 5000})
    assert long_search.status_code == 422 and "text/html" in long_search.headers["content-type"]
    assert "query.q" in long_search.text
    negative = admin.get("/admin/audit", params={"patient_id": -5})
    assert negative.status_code == 422 and "query.patient_id" in negative.text
    assert clinician.get("/patients/abc").status_code == 404
    assert "no page at /patients/abc" in clinician.get("/patients/abc").text
    unknown = clinician.get(f"/sessions/{world.ids['session']}/bogus")
    assert unknown.status_code == 404 and "text/html" in unknown.headers["content-type"]
    api = clinician.get("/api/v1/bogus")  # the API keeps its JSON answer
    assert api.status_code == 404 and api.json() == {"detail": "Not Found"}


def test_patient_list_is_scoped_to_the_clinic(world: World) -> None:
    mine = world.client("clinician").get("/patients")
    theirs = world.client("other_clinician").get("/patients")
    assert mine.status_code == theirs.status_code == 200
    assert ">H1</a>" in mine.text
    assert ">H1</a>" not in theirs.text
    assert ">H1</a>" not in world.client("clinician").get("/patients?q=zzz").text


def test_wizard_redirects_to_the_step_the_session_is_at(world: World) -> None:
    client = world.client("clinician")
    sid = world.ids["session"]  # at rho_tests
    for slug in ("setup", "motor-point", "tuning", "controlled", "summary"):
        r = client.get(f"/sessions/{sid}/{slug}", follow_redirects=False)
        assert r.status_code == 303
        assert r.headers["location"] == f"/sessions/{sid}/rho"
    page = client.get(f"/sessions/{sid}/rho")
    assert page.status_code == 200
    assert 'id="rho-form"' in page.text and 'id="stop-button"' in page.text


def test_setup_page_offers_the_condition_defaults(world: World, db: Session) -> None:
    patient_id = world.ids["patient"]
    client = world.client("clinician")
    # abandoning the session ends its confirmed rho test first
    assert client.post(f"/api/v1/sessions/{world.ids['session']}/close",
                       json={"abandon": True}).status_code == 200
    r = client.patch(f"/api/v1/patients/{patient_id}", json={"condition": "sci"})
    assert r.status_code == 200
    new = client.post(f"/api/v1/patients/{patient_id}/sessions", json={}).json()
    page = client.get(f"/sessions/{new['id']}")
    assert page.url.path == f"/sessions/{new['id']}/setup"
    current = re.search(r'id="current_ma"[^>]*value="([0-9.]+)"', page.text)
    # filled in from session 1 (80 mA), the SCI default named beside it
    assert current and float(current.group(1)) == 80.0
    assert 'id="setup-from-last"' in page.text and "default for SCI: 120 mA" in page.text
    device = re.search(r'<option value="(\d+)" selected>', page.text)
    assert device and int(device.group(1)) == world.ids["device"]
    # the motor point of the earlier session is offered on the motor point page
    setup = {"frequency_hz": 25, "current_ma": 120, "electrode": "50x90 mm",
             "resting_angle_deg": 0, "device_id": world.ids["device"]}
    assert client.post(f"/api/v1/sessions/{new['id']}/setup", json=setup).status_code == 200
    mp = client.get(f"/sessions/{new['id']}")
    assert mp.url.path.endswith("/motor-point")
    assert 'id="stored-spot"' in mp.text and "vastus medialis" in mp.text


def test_history_tables_show_metrics_gains_and_models(world: World, db: Session) -> None:
    s = db.get(TherapySession, world.ids["session"])
    assert s is not None
    rho_run = db.get(Run, world.ids["run"])
    assert rho_run is not None
    runs.request_stop(db, run=rho_run)  # the confirmed rho test is cancelled
    sessions.set_rho(db, session=s, rho_min_us=120, rho_max_us=250)
    run = Run(patient_id=s.patient_id, session_id=s.id, kind="controlled", role="tuned",
              reference="sine", gains_source="tuned", alpha1=1.5, alpha2=2.5, ks=40, beta=3,
              pw_upper_us=250, duration_s=60, ts_s=0.005, status="completed", n_samples=10,
              metrics={"rmse_deg": 3.21, "tec_s": 60.0, "avstd_op_deg": None})
    emp = Run(patient_id=s.patient_id, session_id=s.id, kind="controlled", role="empirical",
              reference="sine", gains_source="empirical", alpha1=1, alpha2=2, ks=30, beta=5,
              pw_upper_us=250, duration_s=60, ts_s=0.005, status="completed", n_samples=10,
              metrics={"rmse_deg": 9.15, "tec_s": 41.5, "avstd_op_deg": None})
    db.add_all([run, emp])
    modeling.create_model_version(db, patient_id=s.patient_id, weights=b"w", run_ids=[],
                                  metrics={"corr_pw_angle": 0.81,
                                           "one_step": {"r2": 0.998, "mse": 0.01},
                                           "free_run": {"r2": 0.4, "rmse_deg": 13.7},
                                           "persistence": {"rmse_deg": 0.2}})
    db.commit()
    page = world.client("admin").get(f"/patients/{world.ids['patient']}/history")
    assert page.status_code == 200
    sine = page.text.split('id="table-sine"')[1].split("</table>")[0]
    assert "9.15" in sine and "3.21" in sine and "41.5" in sine
    models = page.text.split('id="table-models"')[1].split("</table>")[0]
    assert "13.70" in models and "0.998" in models
    assert f"/api/v1/runs/{run.id}/samples.csv" in page.text


def _tuning_session(world: World, db: Session) -> TherapySession:
    s = db.get(TherapySession, world.ids["session"])
    rho_run = db.get(Run, world.ids["run"])
    assert s is not None and rho_run is not None
    runs.request_stop(db, run=rho_run)
    sessions.set_rho(db, session=s, rho_min_us=190, rho_max_us=390)
    s.state = "tuning"  # as after the identification run
    return s


def _cells(html: str, reference: str) -> list[list[str]]:
    table = html.split(f'id="cand-table-{reference}"')[1].split("</table>")[0]
    rows = table.split("<tbody>")[1].split("</tr>")[:-1]
    return [[re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<td>(.*?)</td>", r, re.S)]
            for r in rows]


def test_tuning_page_says_when_no_candidate_reaches_the_reference(world: World,
                                                                  db: Session) -> None:
    s = _tuning_session(world, db)
    db.add(Job(kind="prepare_next_session", state="succeeded", patient_id=s.patient_id,
               session_id=s.id, params={"target": "current"}))
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}
    for reference, tracks in (("sine", True), ("step", False)):
        cost = 4.2 if tracks else 1001.8
        modeling.create_tuning_result(db, session=s, reference=reference, candidates=[
            {"gains": gains, "cost": cost, "rmse_deg": 3.0, "tracks": tracks},
            {"gains": {**gains, "ks": 30.0}, "cost": cost + 0.5, "rmse_deg": 3.1}],  # older shape
            settings={})
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    assert page.status_code == 200
    assert 'id="no-tracking-step"' in page.text and 'id="no-tracking-sine"' not in page.text
    # set_rho without a bound: the platform's rule for rho_max 390 us (the stimulator's 400)
    assert "out of reach with the upper bound of 400 µs" in page.text
    assert "Training the model and tuning the gains for this session (job" in page.text
    sine, step = _cells(page.text, "sine"), _cells(page.text, "step")
    # without stored responses the tuner's flag decides; a penalised cost is never shown
    assert [r[9] for r in sine] == ["yes", "yes"] and [r[9] for r in step] == ["no", "no"]
    assert [r[6] for r in step] == ["does not track"] * 2
    assert "1001" not in page.text.split('id="cand-table-step"')[1].split("</table>")[0]


def test_tracking_on_the_model_is_judged_after_the_transient_with_tec(world: World,
                                                                       db: Session) -> None:
    s = _tuning_session(world, db)
    t = [round(0.1 * k, 1) for k in range(300)]
    ref = [25.0 - 15.0 * math.cos(2 * math.pi * x / 10.0) for x in t]  # 10-40 deg sine
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}

    def cand(g: dict[str, float], cost: float, angle: list[float]) -> dict[str, object]:
        return {"gains": g, "cost": cost, "rmse_deg": 3.0, "tracks": True,
                "cost_std": 0.3, "spread_deg": 0.5, "uncertain": False, "members": 3,
                "response": {"angle_deg": angle, "pw_us": [200.0] * len(t)}}

    modeling.create_tuning_result(db, session=s, reference="sine", candidates=[
        cand(gains, 2.1, [r + 1.0 for r in ref]),                     # follows it
        cand({**gains, "ks": 25.5}, 2.2, [r + 1.2 for r in ref]),     # a near-duplicate
        cand({**gains, "ks": 60.0}, 10.9, [22.0] * len(t)),           # flat 22 deg: "came
        {**cand({**gains, "beta": 1.0}, 1002.96, [0.0] * len(t)),     # within 5 deg once"
         "tracks": False, "uncertain": True, "spread_deg": 4.5},
    ], settings={"t_s": t, "ref_deg": ref})
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    rows = _cells(page.text, "sine")
    assert len(rows) == 3, rows  # the near-duplicate is merged into the best
    assert "(+1)" in rows[0][1]
    assert [r[9] for r in rows] == ["yes", "no", "no"]
    assert rows[0][6].startswith("2.10") and "± 0.30" in rows[0][6]
    assert rows[1][6] == "does not track"  # a flat answer tracks nothing, whatever its cost
    assert rows[2][6] == "does not track"
    assert "1002.96" not in page.text.split('id="cand-table-sine"')[1].split("</table>")[0]
    assert rows[2][10].startswith("models disagree") and 'id="uncertain-sine"' in page.text


def test_the_patients_best_run_so_far_is_marked_and_why_it_is_first_is_said(
        world: World, db: Session) -> None:
    s = _tuning_session(world, db)
    best_run = {"alpha1": 1.0, "alpha2": 2.0, "ks": 30.0, "beta": 5.0}
    model_best = {"alpha1": 2.5, "alpha2": 3.5, "ks": 35.0, "beta": 2.0}
    for reference, kept in (("sine", True), ("step", False)):
        first, second = (best_run, model_best) if kept else (model_best, best_run)
        modeling.create_tuning_result(db, session=s, reference=reference, candidates=[
            {"gains": first, "cost": 4.0, "rmse_deg": 3.5, "tracks": True},
            {"gains": second, "cost": 3.0, "rmse_deg": 3.0, "tracks": True}],
            settings={"incumbent": {"gains": best_run, "recorded_rmse_deg": 4.25,
                                    "model_rmse_deg": 3.5 if kept else 9.0,
                                    "tuner_best_model_rmse_deg": 3.0,
                                    "margin_deg": 0.75 if kept else 4.75, "kept": kept}})
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning").text
    sine, step = _cells(page, "sine"), _cells(page, "step")
    assert "best run so far" in sine[0][1] and "best run so far" not in sine[1][1]
    assert "best run so far" in step[1][1] and "best run so far" not in step[0][1]
    note = re.search(r'id="incumbent-sine">(.*?)</p>', page, re.S)
    assert note is not None and "4.25 deg recorded" in note.group(1)
    assert "own error on that run (0.75 deg)" in note.group(1) and "stays first" in note.group(1)
    note = re.search(r'id="incumbent-step">(.*?)</p>', page, re.S)
    assert note is not None and "ranked first" in note.group(1)


def test_a_model_worse_than_persistence_or_its_predecessor_is_flagged(world: World,
                                                                       db: Session) -> None:
    s = _tuning_session(world, db)
    for metrics in ({"free_run": {"r2": 0.8, "rmse_deg": 2.0}, "persistence": {"rmse_deg": 3.0}},
                    {"free_run": {"r2": -0.156, "rmse_deg": 4.1},
                     "persistence": {"rmse_deg": 3.0}}):
        modeling.create_model_version(db, patient_id=s.patient_id, weights=b"w",
                                      run_ids=[], metrics=metrics)
    db.commit()
    text = world.client("clinician").get(f"/sessions/{s.id}/tuning").text
    assert "The patient's model is not reliable yet" in text  # one line, the reasons folded
    warnings = re.findall(r'class="model-warning">(.*?)</p>', text)
    assert any("worse than its mean angle" in w and "-0.156" in w for w in warnings)
    assert any("above persistence" in w for w in warnings)
    assert any("worse than v1" in w for w in warnings)


class _FormFields(HTMLParser):
    """The form fields of a page and the ids its ``<label for=...>`` name."""

    def __init__(self) -> None:
        super().__init__()
        self.label_for: set[str] = set()
        self.in_label = 0
        self.fields: list[tuple[str, dict[str, str | None], bool]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "label":
            self.in_label += 1
            if a.get("for"):
                self.label_for.add(str(a["for"]))
        if tag in ("input", "select", "textarea") and \
                a.get("type") not in ("hidden", "submit", "button"):
            self.fields.append((tag, a, self.in_label > 0))

    def handle_endtag(self, tag: str) -> None:
        if tag == "label":
            self.in_label -= 1


def _parse(html: str) -> _FormFields:
    parser = _FormFields()
    parser.feed(html)
    return parser


def unlabelled_fields(html: str) -> list[dict[str, str | None]]:
    """Fields with no label: none around them, none naming their id, no aria-label(ledby)."""
    parser = _parse(html)
    return [a for _, a, nested in parser.fields
            if not (nested or a.get("aria-label") or a.get("aria-labelledby")
                    or a.get("id") in parser.label_for)]


def test_every_form_field_has_a_label(world: World) -> None:
    clinician, admin = world.client("clinician"), world.client("admin")
    new = clinician.post("/api/v1/patients", json={"code": "L1", "condition": "sci"}).json()
    setup = clinician.post(f"/api/v1/patients/{new['id']}/sessions", json={}).json()
    pid, sid = world.ids["patient"], world.ids["session"]
    pages = {
        world.client("anon"): ["/login"],
        clinician: ["/patients", "/patients/new", f"/patients/{pid}",
                    f"/patients/{pid}/history", f"/sessions/{sid}/rho",
                    f"/sessions/{setup['id']}/setup"],
        admin: ["/admin/users", "/admin/clinics", "/admin/devices", "/admin/audit"],
    }
    checked = 0
    for client, paths in pages.items():
        for path in paths:
            page = client.get(path)
            assert page.status_code in (200, 401), (path, page.status_code)
            assert unlabelled_fields(page.text) == [], path
            checked += len(_parse(page.text).fields)
    assert checked > 20  # the pages do have forms


def test_static_files_and_plotly_are_served(world: World) -> None:
    anon = world.client("anon")
    assert anon.get("/static/js/runner.js").status_code == 200
    r = anon.get("/vendor/plotly/plotly.min.js")
    assert r.status_code == 200 and len(r.content) > 1_000_000
    icon = anon.get("/favicon.ico")  # what browsers ask for by themselves: no 404
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg")
    assert 'rel="icon"' in anon.get("/login").text


def test_authenticated_pages_and_api_answers_are_not_stored(world: World) -> None:
    client = world.client("clinician")
    for path in (f"/patients/{world.ids['patient']}", f"/api/v1/patients/{world.ids['patient']}",
                 f"/sessions/{world.ids['session']}/rho"):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["cache-control"] == "no-store", path


def test_admin_pages_are_for_admins(world: World) -> None:
    for path in ("/admin/users", "/admin/clinics", "/admin/devices", "/admin/audit"):
        assert world.client("admin").get(path).status_code == 200, path
        assert world.client("clinician").get(path).status_code == 403, path
    audit = world.client("admin").get("/admin/audit")
    assert 'id="verify-chain"' in audit.text


def _session_proposal(*, centred_on_own: bool, runs_near: int = 3):
    import numpy as np

    from nmes.bayes import Assessment, Proposal
    from nmes.bayes.platform import SessionProposal, default_choice
    from nmes.control import RiseGains

    prop = Proposal(RiseGains(2.5, 3.5, 28.0, 4.2), "acquisition", 3.4, (2.1, 5.6), 4.0, 0.01,
                    0.02, 0.05, 6, 0, 500, 420, 0.3,
                    {"trust_radius": 0.2, "p_unsafe_max": 0.05}, runs_near=runs_near,
                    centred_on_own=centred_on_own)
    best = Assessment(RiseGains(2.0, 3.0, 25.0, 4.0), 4.7, (1.9, 11.8), 2.2, 0.2, 0.0, False,
                      False, 0)
    default, why = default_choice(prop)
    t = np.arange(0, 30.0, 0.005)
    return SessionProposal("sine", "proposed", 2, prop, best, default, why, 6, 1, 0, 0, 0.4,
                           t, 25.0 - 15.0 * np.cos(2 * np.pi * t / 10.0), np.full(t.size, 200.0))


def _bayes_tuning(db: Session, s: TherapySession, *, centred_on_own: bool):
    t = [round(0.05 * k, 2) for k in range(600)]
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}
    cands = [{"gains": gains, "cost": 2.1, "rmse_deg": 2.2, "tracks": True},
             {"gains": {**gains, "ks": 40.0}, "cost": 3.0, "rmse_deg": 3.0, "tracks": True}]
    cands, settings = modeling.with_proposal(
        cands, {"t_s": t, "ref_deg": [25.0] * len(t), "trajectory_dt_s": 0.05},
        _session_proposal(centred_on_own=centred_on_own))
    return modeling.create_tuning_result(db, session=s, reference="sine", candidates=cands,
                                         settings=settings)


def _checked(html: str, tuning_id: int) -> list[str]:
    return re.findall(rf'name="pick-{tuning_id}" value="(\d+)" id="[^"]+" checked', html)


def test_tuning_page_shows_the_proposal_and_the_models_best_and_preselects_the_safe_one(
        world: World, db: Session) -> None:
    s = _tuning_session(world, db)
    tr = _bayes_tuning(db, s, centred_on_own=True)
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    assert page.status_code == 200
    box = page.text.split('id="bayes-table-sine"')[1].split("</table>")[0]
    rows = box.split("<tbody>")[1].split("</tr>")[:-1]
    assert "Proposal" in rows[0] and "Model&#39;s best" in rows[1]
    cells = [[re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", r,
                                                                     re.S)] for r in rows]
    # expected RMSE, its 90 % interval, the model's prediction, P(NC), P(bound), runs nearby
    assert cells[0][6:12] == ["3.40", "2.10–5.60", "4.00", "1.0 %", "2.0 %", "3"]
    assert cells[1][6:12] == ["4.70", "1.90–11.80", "2.20", "20.0 %", "0.0 %", "0"]
    assert cells[0][12] == "yes" and cells[1][12] == "no"
    assert "from 6 of this patient" in box and "1 more stopped" in box
    # the proposal (the last candidate) is preselected, and only once on the page
    assert _checked(page.text, tr.id) == [str(len(tr.candidates) - 1)]
    # it is not one of the IGA's ranked candidates
    assert len(_cells(page.text, "sine")) == 2


def test_a_cold_start_proposal_is_offered_but_the_models_best_stays_preselected(
        world: World, db: Session) -> None:
    s = _tuning_session(world, db)
    tr = _bayes_tuning(db, s, centred_on_own=False)
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    assert _checked(page.text, tr.id) == ["0"]
    assert "cold start" in page.text.split('id="bayes-sine"')[1].split("</table>")[0]
    # the clinician's own pick wins over the default
    modeling.choose_gains(db, tuning=tr, user_id=world.ids["clinician"],
                          candidate_index=len(tr.candidates) - 1)
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    assert _checked(page.text, tr.id) == [str(len(tr.candidates) - 1)]


def test_history_page_plots_the_gains_tried_and_the_learning_curve(world: World,
                                                                   db: Session) -> None:
    import json

    s = _tuning_session(world, db)
    tr = _bayes_tuning(db, s, centred_on_own=True)
    modeling.choose_gains(db, tuning=tr, user_id=world.ids["clinician"],
                          candidate_index=len(tr.candidates) - 1)  # the proposal was run
    common = {"patient_id": s.patient_id, "session_id": s.id, "kind": "controlled",
              "reference": "sine", "pw_upper_us": 250, "duration_s": 60, "ts_s": 0.005,
              "n_samples": 10}
    prop = Run(**common, role="tuned", gains_source="tuned", tuning_result_id=tr.id,
               alpha1=2.5, alpha2=3.5, ks=28, beta=4.2, status="completed",
               metrics={"rmse_deg": 3.1, "tec_s": 60.0})
    emp = Run(**common, role="empirical", gains_source="empirical", alpha1=1, alpha2=2, ks=30,
              beta=5, status="completed", metrics={"rmse_deg": 6.5, "tec_s": 60.0})
    lost = Run(**common, role="empirical", gains_source="empirical", alpha1=9, alpha2=9, ks=9,
               beta=9, status="stopped", stop_cause="tracking_lost", stop_t_s=7.0,
               metrics={"rmse_deg": None, "tec_s": None})
    db.add_all([prop, emp, lost])
    db.commit()
    page = world.client("clinician").get(f"/patients/{world.ids['patient']}/history")
    assert page.status_code == 200
    assert 'id="tried-sine"' in page.text and 'id="learning-step"' in page.text
    raw = page.text.split('id="history-data">')[1].split("</script>")[0]
    learning = json.loads(raw)["learning"]["sine"]
    tried = {t["run_id"]: t for t in learning["tried"]}
    assert tried[prop.id]["origin"] == "proposal" and tried[emp.id]["origin"] == "empirical"
    assert tried[lost.id]["rmse_deg"] is None and not tried[lost.id]["complete"]
    assert tried[lost.id]["stop_cause"] == "tracking_lost"
    assert tried[prop.id]["gains"] == {"alpha1": 2.5, "alpha2": 3.5, "ks": 28, "beta": 4.2}
    curve = learning["curve"]
    i = curve["sessions"].index(f"S{s.number}")
    assert curve["tuned"][i] == 3.1 and curve["empirical"][i] == 6.5
    assert curve["best_so_far"][i] == 3.1
    assert curve["expected"][i] == 3.4 and [curve["expected_lo"][i],
                                            curve["expected_hi"][i]] == [2.1, 5.6]


def test_without_a_safe_run_the_page_says_there_is_no_proposal(world: World,
                                                               db: Session) -> None:
    from nmes.bayes.platform import SessionProposal, default_choice

    s = _tuning_session(world, db)
    default, why = default_choice(None)
    none = SessionProposal("sine", "no_safe_run", 1, None, None, default, why, 2, 0, 0, 0, 0.1)
    gains = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}
    cands, settings = modeling.with_proposal([{"gains": gains, "cost": 2.1, "rmse_deg": 2.0,
                                               "tracks": True}],
                                             {}, none)
    assert len(cands) == 1 and settings["bayes"]["proposal_index"] is None
    tr = modeling.create_tuning_result(db, session=s, reference="sine", candidates=cands,
                                       settings=settings)
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning")
    assert 'id="bayes-none-sine"' in page.text and 'id="bayes-table-sine"' not in page.text
    assert "(2 sine runs)" in page.text and _checked(page.text, tr.id) == ["0"]


def test_the_rho_page_says_which_pw_to_run_when_the_steps_do_not_bracket_an_angle() -> None:
    def pts(*pairs: tuple[float, float], complete: bool = True) -> list[dict[str, object]]:
        return [{"pw_us": pw, "angle_deg": a, "complete": complete} for pw, a in pairs]

    def hints(points: list[dict[str, object]]) -> list[str]:
        return rho_hints(points, suggest_rho(points, [], 10.0, 40.0), 10.0, 40.0)

    # the lowest step already passed theta_min (issue 13: no suggestion and no hint before)
    low, = hints(pts((160.0, 10.6), (200.0, 30.0), (240.0, 45.0)))
    assert "lowest, 160 µs, gave 10.6 deg" in low and "lower PW to find rho_min" in low
    high, = hints(pts((100.0, 2.0), (150.0, 12.0), (200.0, 25.0)))
    assert "highest, 200 µs, gave 25.0 deg" in high and "higher PW to find rho_max" in high
    assert len(hints(pts((100.0, 2.0), (120.0, 4.0)))) == 2  # neither angle reached yet
    assert hints(pts((100.0, 2.0), (150.0, 12.0), (250.0, 45.0))) == []  # both bracketed
    assert hints(pts((100.0, 2.0), complete=False)) == []  # an early end is no evidence


def _run(**kw: object) -> Run:
    base: dict[str, object] = {"patient_id": 1, "session_id": 1, "kind": "controlled",
                               "pw_upper_us": 250, "duration_s": 60, "ts_s": 0.005,
                               "status": "completed"}
    return Run(**(base | kw))


def test_the_controlled_plan_names_the_next_run_and_what_closing_gives_up() -> None:
    from backend.services.pages import controlled_plan, ran_s

    done = _run(reference="sine", gains_source="tuned", status="stopped", stop_t_s=59.0)
    short = _run(reference="sine", gains_source="empirical", status="stopped", stop_t_s=12.5)
    assert done.complete and not short.complete  # 59 s of 60 s counts, 12.5 s does not
    plan = controlled_plan([done, short], {"sine"})  # no tuned step gains chosen
    assert [(i["reference"], i["source"], i["done"], i["available"]) for i in plan["items"]] == [
        ("sine", "tuned", True, True), ("sine", "empirical", False, True),
        ("step", "tuned", False, False), ("step", "empirical", False, True)]
    # the incomplete sine run does not count: it is still the next one to do
    assert plan["next"]["label"] == "sine reference, empirical gains"
    assert (plan["n_done"], plan["n_planned"]) == (1, 3)
    assert plan["missing"] == ["sine reference, empirical gains", "step reference, empirical gains"]
    assert controlled_plan([], {"sine", "step"})["n_planned"] == 4
    assert ran_s(done) == 59 and ran_s(short) == 12.5
    assert ran_s(_run(stop_t_s=None)) == 60  # completed: its planned duration
    assert ran_s(_run(status="running")) == 0


def test_the_rho_page_starts_from_last_sessions_values_and_keeps_the_step_pw(
        world: World, db: Session) -> None:
    from backend.services.pages import DEFAULT_STEP_PW_US, rho_step_pw_us

    s = db.get(TherapySession, world.ids["session"])
    rho_run = db.get(Run, world.ids["run"])
    assert s is not None and rho_run is not None
    runs.request_stop(db, run=rho_run)
    sessions.set_rho(db, session=s, rho_min_us=191, rho_max_us=318)
    db.commit()
    client = world.client("clinician")
    first = client.get(f"/sessions/{s.id}")  # session 1 had no earlier session
    assert client.post(f"/api/v1/sessions/{s.id}/close", json={"abandon": True}).status_code == 200
    new = client.post(f"/api/v1/patients/{world.ids['patient']}/sessions", json={}).json()
    setup = {"frequency_hz": 25, "current_ma": 80, "electrode": "50x90 mm",
             "resting_angle_deg": 0, "device_id": world.ids["device"]}
    assert client.post(f"/api/v1/sessions/{new['id']}/setup", json=setup).status_code == 200
    assert client.post(f"/api/v1/sessions/{new['id']}/motor-point",
                       json={"description": "spot"}).status_code == 200
    page = client.get(f"/sessions/{new['id']}/rho").text
    assert "id=\"rho-previous\"" in page and "rho_min 191 µs, rho_max 318 µs" in page
    assert re.search(r'id="rho_min_us"[^>]*value="191"', page)
    assert re.search(r'id="rho_max_us"[^>]*value="318"', page)
    assert re.search(r'id="pw_us"[^>]*value="191"', page)  # the steps start at rho_min
    assert "<details" in page and first.status_code == 200
    # after a step the page offers that step's PW again, not the default
    single = {"mode": "single", "run_id": 7, "pw_us": 220.0}
    assert rho_step_pw_us([single], None) == 220
    assert rho_step_pw_us([], {"rho_min_us": 191.4}) == 191
    assert rho_step_pw_us([], None) == DEFAULT_STEP_PW_US


def test_the_history_page_opens_at_the_progress_across_sessions(world: World,
                                                                db: Session) -> None:
    import json

    s = db.get(TherapySession, world.ids["session"])
    rho_run = db.get(Run, world.ids["run"])
    assert s is not None and rho_run is not None
    runs.request_stop(db, run=rho_run)
    sessions.set_rho(db, session=s, rho_min_us=120, rho_max_us=250, pw_upper_us=240)
    s.comfort_0_10 = 3
    common = {"patient_id": s.patient_id, "session_id": s.id, "kind": "controlled",
              "reference": "sine", "pw_upper_us": 240, "duration_s": 60, "ts_s": 0.005,
              "n_samples": 10, "status": "completed", "alpha1": 1, "alpha2": 2, "ks": 30,
              "beta": 5}
    db.add_all([Run(**common, role="tuned", gains_source="tuned",
                    metrics={"rmse_deg": 4.2, "tec_s": 60.0}),
                Run(**common, role="empirical", gains_source="empirical",
                    metrics={"rmse_deg": 6.5, "tec_s": 60.0}),
                Run(**common | {"status": "stopped", "stop_t_s": 5.0}, role="empirical",
                    gains_source="empirical", metrics={"rmse_deg": 1.0, "tec_s": 5.0})])
    db.commit()
    page = world.client("clinician").get(f"/patients/{world.ids['patient']}/history").text
    assert page.index('id="progress-chart"') < page.index('id="table-sine"')
    assert '<details class="fold" id="detail-metrics">' in page  # folded: no "open"
    progress = json.loads(page.split('id="history-data">')[1].split("</script>")[0])["progress"]
    assert progress["sessions"] == [f"S{s.number}"]
    assert progress["dates"] == [s.session_date.isoformat()]
    assert (progress["rho_min_us"], progress["rho_max_us"], progress["pw_upper_us"]) == (
        [120], [250], [240])
    assert progress["current_ma"] == [80] and progress["comfort_0_10"] == [3]
    # the best counted run of the reference: the stopped 1.0 deg run does not count
    assert progress["rmse_sine_deg"] == [4.2] and progress["rmse_step_deg"] == [None]


def test_a_clinic_sets_its_time_zone_and_its_pages_show_times_in_it(world: World,
                                                                    db: Session) -> None:
    import datetime as dt

    from backend.models import AuditEntry, Clinic

    admin, cid = world.client("admin"), world.ids["clinic_a"]
    bad = admin.patch(f"/api/v1/clinics/{cid}", json={"timezone": "Mars/Olympus"})
    assert bad.status_code == 422 and "unknown time zone" in bad.text
    assert world.client("clinic_admin").patch(f"/api/v1/clinics/{cid}",
                                              json={"timezone": "UTC"}).status_code == 403
    r = admin.patch(f"/api/v1/clinics/{cid}", json={"timezone": "Europe/Zurich"})
    assert r.status_code == 200 and r.json()["timezone"] == "Europe/Zurich"
    clinic = db.get(Clinic, cid)
    assert clinic is not None
    db.refresh(clinic)
    assert clinic.timezone == "Europe/Zurich"
    entry = db.scalar(select(AuditEntry).where(AuditEntry.resource == "clinic")
                      .order_by(AuditEntry.id.desc()).limit(1))
    assert entry is not None and entry.detail["timezone"] == {"old": "UTC", "new": "Europe/Zurich"}
    page = admin.get("/admin/audit", params={"limit": 1}).text
    newest = db.scalar(select(AuditEntry).order_by(AuditEntry.id.desc()).limit(1))
    assert newest is not None
    local = newest.at.astimezone(ZoneInfo("Europe/Zurich"))
    assert local.strftime("%Y-%m-%d %H:%M:%S ") + local.tzname() in page
    assert "When (Europe/Zurich)" in page
    assert local.utcoffset() != dt.timedelta(0)  # the check means something


def test_the_page_and_the_api_preselect_the_science_cores_recommendation(
        world: World, db: Session) -> None:
    """settings.recommendation (nmes.recommend, the study's rule) decides the preselection;
    a recommended empirical set says so, also when it is today's (a first session's fallback)."""
    s = _tuning_session(world, db)
    tuned = {"alpha1": 2.0, "alpha2": 3.0, "ks": 25.0, "beta": 4.0}
    set1 = paper.gains_dict(paper.EMPIRICAL_GAINS[0])
    tr = modeling.create_tuning_result(db, session=s, reference="sine", candidates=[
        {"gains": tuned, "cost": 3.0, "rmse_deg": 3.0, "tracks": True},
        {"gains": set1, "cost": 4.0, "rmse_deg": 4.0, "tracks": True, "source": "fallback"}],
        settings={"recommendation": {"index": 1, "kind": "fallback",
                                     "reason": "the paper's empirical set 1: the models disagree"},
                  "pw0_us": 190.0, "pw_upper_us": 400.0})
    db.commit()
    page = world.client("clinician").get(f"/sessions/{s.id}/tuning").text
    assert _checked(page, tr.id) == ["1"]
    rec = re.search(r'id="recommendation-sine" data-kind="(\w+)" data-index="(\d+)"', page)
    assert rec and rec.groups() == ("fallback", "1")
    assert "Safe fallback" in page and "today&#39;s empirical set" in page
    assert re.search(r'id="tuned-for-sine">; tuned for PW0 \(rho_min\) 190 µs and a PW bound '
                     r"of 400 µs \(today(&#39;|')s\)", page), page.split("tuned-for-sine")[1][:200]
    api = world.client("clinician").get(f"/api/v1/tuning-results/{tr.id}").json()
    assert api["recommendation"]["index"] == 1 and api["recommendation"]["kind"] == "fallback"
    assert api["recommendation"]["empirical_set"] == 1 and not api["recommendation"]["stale"]
    assert api["recommendation"]["tuned_for"] == {"pw0_us": 190.0, "pw_upper_us": 400.0}
