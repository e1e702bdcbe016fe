"""Continuity in chromium: a patient's second session starts where the first ended (setup
filled in from it, with a banner saying so; the stored motor point shown and reusable), and
the step pages say what to do with the patient (issue 13, Outcome 7)."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest

from tests.browser.stack import Stack, api_client, launch_browser, login, new_page, running_stack

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server only: no run is started."""
    yield from running_stack(tmp_path_factory, "continuity-stack")


def test_the_second_session_starts_where_the_first_ended(stack: Stack) -> None:
    c = api_client(stack, "clin_a")
    pid = c.post("/api/v1/patients", json={"code": "CONT1", "condition": "sci"}).json()["id"]
    s1 = c.post(f"/api/v1/patients/{pid}/sessions", json={}).json()["id"]
    c.post(f"/api/v1/sessions/{s1}/setup", json={
        "current_ma": 105, "frequency_hz": 30, "resting_angle_deg": 4,
        "device_id": stack.ids["device"]}).raise_for_status()
    c.post(f"/api/v1/sessions/{s1}/motor-point", json={
        "description": "two fingers above the patella", "x_mm": 20, "y_mm": 90}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{s1}/close", json={"abandon": True}).raise_for_status()
    s2 = c.post(f"/api/v1/patients/{pid}/sessions", json={}).json()["id"]
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser, width=1024, height=768)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{s2}")
        page.wait_for_url(re.compile(r".*/setup$"))
        assert "Filled in from session 1" in page.inner_text("#setup-from-last")
        assert float(page.input_value("#current_ma")) == 105  # not the SCI default of 120 mA
        assert float(page.input_value("#frequency_hz")) == 30
        assert float(page.input_value("#resting_angle_deg")) == 4
        assert page.is_visible("#patient-guide")
        page.click("#setup-form button[type=submit]")
        page.wait_for_url(re.compile(r".*/motor-point$"))
        assert page.is_visible("#prev-spot") and page.is_visible("#stored-spot")
        assert "two fingers above the patella" in page.inner_text("#stored-spot")
        assert "About" in page.inner_text("#patient-guide")  # how long the step takes
        assert not page.js_errors, page.js_errors
        browser.close()
