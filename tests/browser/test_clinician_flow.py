"""Playwright in Debian's chromium against the real server, a real worker and a simulated bridge.

Screenshots of every step go to ``$NMES_UI_SCREENSHOTS/<test name>/`` when that variable
names a folder, else to ``ui-screenshots/<test name>/`` under pytest's temp dir (printed at the
end of each test) so that a person can look at them; never into the checkout.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.browser.stack import (
    FLOW_BRIDGE_ARGS,
    RUN_TIMEOUT_MS,
    Shots,
    Stack,
    api_client,
    confirm_run,
    controlled_session,
    launch_browser,
    login,
    new_page,
    running_stack,
    wait_run_end,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Server + simulated SCI bridge (+ worker when this build has ``nmes worker``)."""
    yield from running_stack(tmp_path_factory, "ui-stack", bridge="sci", worker=True,
                             bridge_args=FLOW_BRIDGE_ARGS)


@pytest.fixture(scope="module")
def browser(stack: Stack) -> Iterator[Any]:
    with playwright_api.sync_playwright() as p:
        b = launch_browser(p)
        yield b
        b.close()


def create_patient(page: Any, shots: Shots, code: str) -> int:
    page.click("text=New patient")
    page.get_by_label("Code (pseudonym, letters, digits, - and _)").fill(code)
    page.get_by_label("spinal cord injury (SCI)").check()
    page.get_by_label("Injury level (e.g. T10)").fill("T10")
    shots(page, "new_patient_form")
    page.click("#patient-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/patients/\d+$"))
    return int(page.url.rsplit("/", 1)[1])


def do_setup_and_motor_point(page: Any, shots: Shots, *, stored_spot: bool) -> None:
    page.wait_for_url(re.compile(r".*/setup$"))
    assert page.input_value("#current_ma") == "120"  # SCI default
    shots(page, "setup")
    page.click("#setup-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/motor-point$"))
    if stored_spot:
        assert page.is_visible("#stored-spot") and page.is_visible("#prev-spot")
        page.click("#use-stored")
    else:
        page.click("#thigh", position={"x": 150, "y": 250})
        page.get_by_label("Motor threshold found (mA)").fill("35")
    assert page.input_value("#x_mm") != ""
    shots(page, "motor_point")
    page.click("#motor-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/rho$"))


def do_rho_tests(page: Any, shots: Shots) -> None:
    # from below rho_min up: 160 us reached 10.6 deg (above theta_min) in one run on a loaded
    # machine, which left rho_min without a step below it; 100 us stays below
    for n, pw in enumerate((100, 160, 220, 280, 340, 390)):
        page.fill("#pw_us", str(pw))
        page.click("#run-rho")
        confirm_run(page)
        if n == 0:
            page.wait_for_timeout(2500)
            shots(page, "rho_test_live", full_page=False)
        page.wait_for_load_state("load")
        page.wait_for_function(f"document.querySelectorAll('#rho-table tbody tr').length > {n}"
                               " && !document.querySelector('#rho-table td[colspan]')",
                               timeout=RUN_TIMEOUT_MS)
        if page.input_value("#rho_max_us"):
            break
    page.wait_for_timeout(500)
    assert page.input_value("#rho_min_us"), "no rho_min suggested from the steps"
    if not page.input_value("#rho_max_us"):
        page.fill("#rho_max_us", "390")
        page.press("#rho_max_us", "Tab")  # leaving the field proposes it as the upper bound
        assert page.input_value("#pw_upper_us") == "390"
    shots(page, "rho_result")
    page.click("#rho-form button[type=submit]")
    page.wait_for_url(re.compile(r".*/(identification|tuning)$"))


def do_identification(page: Any, shots: Shots) -> None:
    page.click("#run-identification")
    confirm_run(page)
    page.wait_for_timeout(8000)
    shots(page, "identification_live", full_page=False)
    wait_run_end(page)
    shots(page, "identification_done")
    page.click("#identification-done")
    page.wait_for_url(re.compile(r".*/tuning$"))


def do_tuning(page: Any, shots: Shots, *, expect_prepared: bool) -> None:
    if page.is_visible("#start-tuning"):
        assert not expect_prepared, "the second session should use the prepared gains"
        # storing the identification run queued the training and tuning already: the page
        # follows that job (button disabled) and reloads when it is done
        if page.is_enabled("#start-tuning"):
            page.click("#start-tuning")
        page.wait_for_timeout(1500)
        shots(page, "tuning_progress")
        page.wait_for_selector("#choose-form", timeout=600_000)
    page.wait_for_load_state("load")
    # a later session's gains tuned for the last session's rho are tuned again for today's
    # first: the page waits for that job and reloads (the button is disabled meanwhile)
    page.wait_for_selector("#use-gains:not([disabled])", timeout=600_000)
    page.wait_for_timeout(1000)
    assert page.locator(".candidates").count() == 2  # sine and step
    # pick the second-best sine candidate from the keyboard (the only one when the tuner's
    # candidates were all near-duplicates, merged into one), keep the best step one
    sine_tuning = page.get_attribute(".candidates[data-reference=sine]", "data-tuning")
    n_sine = page.locator(f"[id^='pick-{sine_tuning}-']:not([id$='-bayes'])").count()
    assert n_sine >= 1, "no sine candidate to pick"
    # one recommendation per reference on top; another pick is behind the reference's details
    assert page.locator(".recommendations .recommendation").count() == 2
    page.click("#details-sine > summary")
    page.focus(f"#pick-{sine_tuning}-{min(1, n_sine - 1)}")
    page.keyboard.press("Space")
    shots(page, "tuning_candidates")
    page.click("#use-gains")
    page.wait_for_url(re.compile(r".*/controlled$"))


def do_controlled(page: Any, shots: Shots) -> None:
    for ref in ("sine", "step"):
        for src in ("tuned", "empirical"):
            if page.is_visible("#skip-rest"):
                page.click("#skip-rest")
            page.click(f"#run-{ref}-{src}")
            confirm_run(page)
            page.wait_for_timeout(6000)
            shots(page, f"controlled_{ref}_{src}_live", full_page=False)
            wait_run_end(page)
            # the suite's clinics rest 0 s between runs (the server's rule): no rest runs, so
            # its controls stay hidden (the walk test runs a short rest between its runs)
            assert page.is_hidden("#rest-timer") and page.is_hidden("#skip-rest")
            shots(page, f"controlled_{ref}_{src}_metrics")
    page.once("dialog", lambda d: d.accept())
    page.click("#close-session")
    page.wait_for_url(re.compile(r".*/summary$"))
    shots(page, "session_closed")


def test_other_clinic_cannot_reach_the_patient(stack: Stack, browser: Any,
                                                shots_root: Path) -> None:
    owner = api_client(stack, "clin_a")
    patient = owner.post("/api/v1/patients", json={"code": "X9", "condition": "sci"}).json()
    session = owner.post(f"/api/v1/patients/{patient['id']}/sessions", json={}).json()
    shots = Shots(shots_root, "other_clinic")
    page = new_page(browser)
    login(page, stack, "clin_b")
    assert "X9" not in page.inner_text("#patient-table")
    for path in (f"/patients/{patient['id']}", f"/patients/{patient['id']}/history",
                 f"/sessions/{session['id']}", f"/sessions/{session['id']}/setup"):
        response = page.goto(f"{stack.url}{path}")  # typing the URL
        assert response.status == 403, path
        assert "belongs to another clinic" in page.inner_text("main")
    shots(page, "forbidden")
    print(f"screenshots: {shots.dir}")


def test_one_click_one_run_and_stop_shown_from_the_live_stream(stack: Stack, browser: Any,
                                                               shots_root: Path) -> None:
    """A double click plans one run; STOP (click, then Escape) reaches the bridge and the
    page shows the end, pushed by the live stream, with its cause in words."""
    _, sid = controlled_session(stack)
    shots = Shots(shots_root, "stop_button")
    page = new_page(browser)
    login(page, stack, "clin_a")
    page.goto(f"{stack.url}/sessions/{sid}")
    page.wait_for_url(re.compile(r".*/controlled$"))
    client = api_client(stack, "clin_a")
    for how in ("click", "Escape"):
        if page.is_visible("#skip-rest"):
            page.click("#skip-rest")
        before = {r["id"] for r in client.get(f"/api/v1/sessions/{sid}/runs").json()}
        page.dblclick("#run-sine-empirical")  # one click, one run
        confirm_run(page)
        page.wait_for_function("document.querySelector('#run-progress').value > 5",
                               timeout=30_000)
        new = [r for r in client.get(f"/api/v1/sessions/{sid}/runs").json()
               if r["id"] not in before]
        assert len(new) == 1, new
        shots(page, f"running_before_{how}", full_page=False)
        if how == "click":
            page.click("#stop-button")
        else:
            page.keyboard.press("Escape")
        page.wait_for_function("window.__nmesStopShown", timeout=30_000)
        wait_run_end(page)
        stop = page.evaluate("window.__nmesStop")
        shown = page.evaluate("window.__nmesStopShown")
        run = client.get(f"/api/v1/runs/{stop['runId']}").json()
        assert run["status"] == "stopped" and run["stop_cause"] == "browser_stop"
        assert run["stop_t_s"] is not None and run["stop_t_s"] < run["duration_s"] - 1
        assert shown["runId"] == run["id"] and shown["cause"] == "browser_stop"
        assert "Stopped by the clinician" in page.inner_text("#run-panel")
        assert "incomplete" in page.inner_text("#run-metrics")
        assert page.is_hidden("#stop-button")
        bridge_at = stack.bridge_stop_times().get(run["id"])
        assert bridge_at is not None, "the bridge did not log the stop request"
        latency_s = bridge_at - stop["clickedAt"] / 1000
        shown_s = (shown["at"] - stop["clickedAt"]) / 1000
        # measured, not asserted (timings on a shared machine are noisy): printed for the
        # report; the order must hold whatever the load
        print(f"{how}: bridge got the stop {latency_s * 1000:.0f} ms after the click, the page "
              f"showed it stopped {shown_s * 1000:.0f} ms after the click")
        assert latency_s > -0.05 and shown_s > 0
        shots(page, f"stopped_by_{how}")
    assert not page.js_errors
    print(f"screenshots: {shots.dir}")


def check_lazy_run_plots(page: Any) -> None:
    """Scroll through the runs as a reader would: each plot draws when it comes into view.

    Jumping straight to the last run would skip the others (they draw only when seen), so
    each one is brought into view in turn and must draw; a load error fails the test.
    """
    plots = page.locator(".plot.lazy")
    assert plots.count() > 0
    for i in range(plots.count()):
        plot = plots.nth(i)
        plot.scroll_into_view_if_needed()
        handle = plot.element_handle()
        page.wait_for_function("e => e.dataset.plotted || e.textContent", arg=handle,
                               timeout=30_000)
        assert plot.get_attribute("data-plotted") == "1", plot.inner_text()


def test_two_sessions_and_admin_history(stack: Stack, browser: Any, shots_root: Path) -> None:
    shots = Shots(shots_root, "two_sessions")
    page = new_page(browser)
    login(page, stack, "clin_a")
    shots(page, "patients")
    patient_id = create_patient(page, shots, "P1")
    shots(page, "patient_page")
    # session 1: every step, both references, tuned and empirical runs
    page.click("#start-session")
    do_setup_and_motor_point(page, shots, stored_spot=False)
    do_rho_tests(page, shots)
    do_identification(page, shots)
    do_tuning(page, shots, expect_prepared=False)
    do_controlled(page, shots)
    # the next session is prepared (model retrained, gains tuned) when session 1 closes
    page.goto(f"{stack.url}/patients/{patient_id}")
    page.wait_for_selector("#status-gains .badge.ok", timeout=600_000)
    shots(page, "patient_next_session_ready")
    page.click("#start-session")
    do_setup_and_motor_point(page, shots, stored_spot=True)
    do_rho_tests(page, shots)
    assert page.url.endswith("/tuning")  # later sessions skip the identification run
    # the prepared gains come with the Bayesian optimiser's view of session 1's runs (once
    # they are tuned again for today's rho, when it moved)
    page.wait_for_selector("#choose-form")
    page.wait_for_selector("#use-gains:not([disabled])", timeout=600_000)
    page.wait_for_load_state("load")
    for ref in ("sine", "step"):
        assert page.locator(f"#bayes-table-{ref}, #bayes-none-{ref}").count() == 1, ref
    if page.locator("#bayes-table-sine").count():
        page.click("#details-sine > summary")  # the optimiser's figures are folded
        assert page.locator("#bayes-table-sine .bayes-model_best").count() == 1
        assert page.inner_text("#bayes-table-sine .bayes-proposal .expected-rmse").strip()
        shots(page, "tuning_bayes")
    do_tuning(page, shots, expect_prepared=True)
    do_controlled(page, shots)
    # an admin reviews the history
    admin = new_page(browser)
    login(admin, stack, "admin")
    admin.goto(f"{stack.url}/patients/{patient_id}/history")
    # the page opens at the patient's progress; the per-session detail is folded
    admin.wait_for_selector("#progress-chart .main-svg")
    assert admin.is_hidden("#table-sine")
    shots(admin, "admin_history_progress", full_page=False)
    for fold in ("metrics", "bars", "learning", "gains", "models", "runs"):
        admin.click(f"#detail-{fold} > summary")
    admin.wait_for_selector("#bar-sine .main-svg")
    for ref in ("sine", "step"):  # the gains tried and the learning curve
        admin.wait_for_selector(f"#tried-{ref} .main-svg")
        admin.wait_for_selector(f"#learning-{ref} .main-svg")
    rows = admin.locator("#table-sine tbody tr")
    assert rows.count() == 2
    for table in ("#table-sine", "#table-step"):
        text = admin.inner_text(table)
        assert "Mean (std)" in text
        rows_text = [r.split("\t") for r in admin.inner_text(f"{table} tbody").splitlines()]
        sessions = {r[0]: r for r in rows_text if r[0].startswith("S")}
        assert set(sessions) == {"S1", "S2"}, rows_text
        # both gain sets ran: numbers or NC everywhere; only AvStd OP (step) of an NC run is "—"
        allowed = {3, 6} if table == "#table-step" else set()
        for cells in sessions.values():
            assert {i for i, c in enumerate(cells) if c.strip() == "—"} <= allowed, rows_text
    assert admin.locator("#table-models tbody tr").count() >= 2
    shots(admin, "admin_history_top", full_page=False)
    check_lazy_run_plots(admin)
    assert admin.locator("text=model (simulated)").count() > 0
    shots(admin, "admin_history_full")
    tablet = new_page(browser, width=800, height=1180)
    login(tablet, stack, "admin")
    tablet.goto(f"{stack.url}/patients/{patient_id}/history")
    shots(tablet, "admin_history_tablet", full_page=False)
    for p in (admin, tablet):  # nothing wider than the screen: no sideways scrolling
        assert p.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), \
            p.viewport_size
    assert not page.js_errors and not admin.js_errors
    print(f"screenshots: {shots.dir}")
