"""A whole later session in chromium, click by click: four controlled runs in at most 20 clicks.

Issue 30: a session with four controlled runs took 25-30 clicks. The patient's first session
is set up through the API (identification run on the simulated bridge, closed: the worker
prepares the next session's model and gains); the second is walked in the browser from the
patient page to the closed summary, every click counted (a click, a key that submits, an
accepted browser dialog) and every step screenshot (``$NMES_UI_SCREENSHOTS/session_walk/``,
else under pytest's temp dir, as the other browser tests do). The live run is checked on the
way: the large "STIMULATING" state with current and frequency, the live angle, reference,
error and PW readouts, and the session clock.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from nmes.protocols import session_pw_upper_us
from tests.browser.stack import (
    FLOW_BRIDGE_ARGS,
    RUN_TIMEOUT_MS,
    Shots,
    Stack,
    api_client,
    launch_browser,
    login,
    new_page,
    running_stack,
    wait_run_end,
    wait_run_finished,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")
CLICK_GOAL = 20
WALK_REST_S = 8.0
"""The walk clinic's rest between runs (s): the protocol's 180 s, shortened for the test."""
"""Issue 30's goal: a session with four controlled runs in at most this many clicks."""


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Server + simulated SCI bridge + worker (the next session is prepared)."""
    yield from running_stack(tmp_path_factory, "walk-stack", bridge="sci", worker=True,
                             bridge_args=FLOW_BRIDGE_ARGS)


class Clicks:
    """The clinician's actions on the way, counted and named."""

    def __init__(self, page: Any) -> None:
        self.page = page
        self.log: list[str] = []

    def click(self, selector: str, **kw: Any) -> None:
        self.log.append(selector)
        self.page.click(selector, **kw)


def first_session_through_the_api(stack: Stack) -> int:
    """Patient WALK1 with a closed first session (set up, motor point, rho, a full
    identification run); returns the patient id once the next session is prepared."""
    c = api_client(stack, "clin_a")
    p = c.post("/api/v1/patients", json={"code": "WALK1", "condition": "sci"}).json()
    sid = c.post(f"/api/v1/patients/{p['id']}/sessions", json={}).json()["id"]
    c.post(f"/api/v1/sessions/{sid}/setup", json={
        "current_ma": 120, "resting_angle_deg": 0, "device_id": stack.ids["device"]}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/motor-point", json={
        "description": "rectus femoris motor point", "x_mm": 10, "y_mm": 150,
        "threshold_ma": 35}).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/rho", json={"rho_min_us": 190, "rho_max_us": 330}
           ).raise_for_status()
    run = c.post(f"/api/v1/sessions/{sid}/runs", json={"kind": "identification"}).json()
    c.post(f"/api/v1/runs/{run['id']}/confirm").raise_for_status()
    wait_run_finished(c, run["id"], timeout_s=180)
    c.post(f"/api/v1/sessions/{sid}/identification/complete").raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/tuning/complete",
           json={"allow_without_tuned_gains": True}).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/close", json={}).raise_for_status()
    return int(p["id"])


def wait_prepared(page: Any, stack: Stack, patient_id: int) -> None:
    page.goto(f"{stack.url}/patients/{patient_id}")
    page.wait_for_selector("#status-gains .badge.ok", timeout=600_000)


def test_a_later_session_with_four_controlled_runs_in_at_most_20_clicks(
        stack: Stack, shots_root: Path) -> None:
    patient_id = first_session_through_the_api(stack)
    with clinic_rest(stack, WALK_REST_S):
        walk_a_later_session(stack, shots_root, patient_id)


@contextlib.contextmanager
def clinic_rest(stack: Stack, rest_s: float) -> Iterator[None]:
    """The clinic's rest between runs set to ``rest_s`` (the server's rule), then back to 0
    (the suite's default, for the module's other tests on the same stack)."""
    admin = api_client(stack, "admin")
    url = f"/api/v1/clinics/{stack.ids['clinic_a']}"
    admin.patch(url, json={"rest_between_runs_s": rest_s}).raise_for_status()
    try:
        yield
    finally:
        admin.patch(url, json={"rest_between_runs_s": 0}).raise_for_status()


def walk_a_later_session(stack: Stack, shots_root: Path, patient_id: int) -> None:
    """Session 2 walked click by click; the server's short rest runs out between the runs."""
    shots = Shots(shots_root, "session_walk")
    with playwright_api.sync_playwright() as pw:
        browser = launch_browser(pw)
        page = new_page(browser)
        login(page, stack, "clin_a")
        wait_prepared(page, stack, patient_id)
        clicks = Clicks(page)
        shots(page, "patient_next_session_ready")
        clicks.click("#start-session")
        page.wait_for_url(re.compile(r".*/setup$"))
        shots(page, "setup")
        clicks.click("#setup-form button[type=submit]")
        page.wait_for_url(re.compile(r".*/motor-point$"))
        assert page.is_visible("#thigh-view") and "front view" in page.inner_text("#thigh-view")
        assert page.is_hidden("#spot")  # no mark before a spot is placed
        clicks.click("#use-stored")
        shots(page, "motor_point")
        clicks.click("#motor-form button[type=submit]")
        page.wait_for_url(re.compile(r".*/rho$"))
        # last session's values are the starting point: one check step at rho_min
        assert page.input_value("#rho_min_us") == "190"
        assert page.input_value("#rho_max_us") == "330"
        assert page.input_value("#pw_us") == "190"
        shots(page, "rho_start")
        clicks.click("#run-rho")
        page.wait_for_selector("#confirm-dialog[open]")
        clicks.click("#confirm-start")
        page.wait_for_selector("#stop-button", state="visible")
        page.wait_for_function("document.querySelectorAll('#rho-table tbody tr td[colspan]')"
                               ".length === 0", timeout=RUN_TIMEOUT_MS)
        page.wait_for_load_state("load")
        assert page.input_value("#pw_us") == "190"  # the step PW is kept, not reset
        shots(page, "rho_checked")
        clicks.click("#rho-form button[type=submit]")
        page.wait_for_url(re.compile(r".*/tuning$"))  # later sessions: no identification
        page.wait_for_selector("#choose-form")
        page.wait_for_timeout(1000)
        shots(page, "tuning")
        tuning_clicks_before = len(clicks.log)
        clicks.click("#use-gains")
        tuning_clicks = len(clicks.log) - tuning_clicks_before
        page.wait_for_url(re.compile(r".*/controlled$"))
        shots(page, "controlled_start")
        # the rest after the rho check step may still run (the server's count): it ends alone
        page.wait_for_selector("#rest-timer", state="hidden",
                               timeout=int(WALK_REST_S * 1000) + 10_000)
        assert page.is_hidden("#skip-rest") and page.is_hidden("#rest-timer")
        assert "0 of 4 planned runs complete" in page.inner_text("#plan-count")
        for n in range(1, 9):  # four runs; an incomplete one is repeated (and counted)
            if not page.locator("#run-next").count():
                break
            label = page.inner_text("#run-next")
            clicks.click("#run-next")
            page.wait_for_selector("#confirm-dialog[open]")
            clicks.click("#confirm-start")
            page.wait_for_selector("#stop-button", state="visible")
            if n == 1:  # the live run reads at a glance
                page.wait_for_function("document.querySelector('#stim-state').classList"
                                       ".contains('on')", timeout=30_000)
                page.wait_for_timeout(3000)
                assert page.inner_text("#stim-words") == "STIMULATING"
                assert "120" in page.inner_text("#stim-settings")
                assert "Hz" in page.inner_text("#stim-settings")
                for ro in ("#ro-angle", "#ro-ref", "#ro-error", "#ro-pw"):
                    assert re.fullmatch(r"-?\d+(\.\d)?", page.inner_text(ro)), ro
                assert page.inner_text("#ro-bound") == f"{session_pw_upper_us(330):.0f}"
                assert re.search(r"Session \d+:\d\d · stimulation \d+:\d\d",
                                 page.inner_text("#session-clock"))
            else:
                page.wait_for_timeout(4000)
            shots(page, f"controlled_{n}_live", full_page=False)
            wait_run_end(page)
            assert page.inner_text("#stim-words") == "Stimulation off"
            which = re.sub(r"\W+", "_", label.split(": ")[-1])
            shots(page, f"controlled_{n}_done_{which}")
            assert page.is_visible("#rest-timer") and page.is_visible("#skip-rest")
            # the rest runs out by itself (no click): its controls go
            page.wait_for_selector("#rest-timer", state="hidden",
                                   timeout=int(WALK_REST_S * 1000) + 10_000)
            assert page.is_hidden("#skip-rest")
        assert "4 of 4 planned runs complete" in page.inner_text("#plan-count")
        assert page.is_visible("#plan-done")
        # nothing is given up: the close button is the primary one and closes at once
        assert "primary" in (page.get_attribute("#close-session", "class") or "")
        clicks.click("#close-session")
        page.wait_for_url(re.compile(r".*/summary$"))
        shots(page, "session_closed")
        n_clicks = len(clicks.log)
        print(f"session walk: {n_clicks} clicks (tuning page: {tuning_clicks}): "
              f"{', '.join(clicks.log)}")
        print(f"screenshots: {shots.dir}")
        assert not page.js_errors, page.js_errors
        assert n_clicks <= CLICK_GOAL, clicks.log
        browser.close()


def test_closing_early_says_how_many_planned_runs_are_complete_and_what_is_lost(
        stack: Stack, shots_root: Path) -> None:
    from tests.browser.stack import controlled_session

    _, sid = controlled_session(stack, code="CLOSE1")
    shots = Shots(shots_root, "close_early")
    with playwright_api.sync_playwright() as pw:
        browser = launch_browser(pw)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/controlled$"))
        # no tuned gains were chosen: two planned runs (empirical), neither done
        assert "0 of 2 planned runs complete" in page.inner_text("#plan-count")
        assert "primary" in (page.get_attribute("#run-next", "class") or "")
        assert "primary" not in (page.get_attribute("#close-session", "class") or "")
        shots(page, "controlled_page")
        messages: list[str] = []

        def dismiss(dialog: Any) -> None:
            messages.append(dialog.message)
            dialog.dismiss()

        page.once("dialog", dismiss)
        page.click("#close-session")
        page.wait_for_timeout(300)
        assert messages and "0 of 2 planned runs complete" in messages[0], messages
        assert "sine reference, empirical gains" in messages[0]
        assert "step reference, empirical gains" in messages[0]
        assert page.url.endswith("/controlled")  # dismissed: still open
        assert api_client(stack, "clin_a").get(f"/api/v1/sessions/{sid}").json()[
            "state"] == "controlled"
        assert not page.js_errors, page.js_errors
        browser.close()


def test_a_pw_held_at_its_bound_for_seconds_is_flagged_as_fatigue(stack: Stack,
                                                                   shots_root: Path) -> None:
    """A bound just above rho_min: the controller rides it from the start of a sine run, and
    the live panel says so once it has held there for 3 s."""
    from tests.browser.stack import confirm_run, controlled_session

    _, sid = controlled_session(stack, code="FAT1", pw_upper_us=200)
    shots = Shots(shots_root, "fatigue")
    with playwright_api.sync_playwright() as pw:
        browser = launch_browser(pw)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/controlled$"))
        page.click("#run-next")
        confirm_run(page)
        assert page.is_hidden("#near-bound")
        page.wait_for_selector("#near-bound", state="visible", timeout=30_000)
        text = page.inner_text("#near-bound")
        assert "bound (200 µs)" in text and "fatigue" in text, text
        shots(page, "pw_at_bound", full_page=False)
        page.click("#stop-button")
        wait_run_end(page)
        assert not page.js_errors, page.js_errors
        browser.close()
