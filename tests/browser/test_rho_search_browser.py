"""The automatic rho search in chromium: its rest is explained (why, countdown, next step).

Issue 13: the search paused 60 s with nothing said. The run panel now shows, during each rest,
why the stimulation is off, how long is left (the bridge's own ``rest_left_s`` column) and the
PW of the next step (``next_pw_us``), and hides it again when the search ends.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator

import pytest

from tests.browser.stack import (
    Stack,
    api_client,
    confirm_run,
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
    """Server + simulated SCI bridge (no worker: no job is needed)."""
    yield from running_stack(tmp_path_factory, "rho-stack", bridge="sci")


def rho_session(stack: Stack) -> int:
    """A SCI patient's first session at the rho step (set up through the API)."""
    c = api_client(stack, "clin_a")
    p = c.post("/api/v1/patients", json={"code": "RHO1", "condition": "sci"}).json()
    sid = int(c.post(f"/api/v1/patients/{p['id']}/sessions", json={}).json()["id"])
    c.post(f"/api/v1/sessions/{sid}/setup", json={
        "current_ma": 120, "resting_angle_deg": 0, "device_id": stack.ids["device"]}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/motor-point",
           json={"description": "test spot"}).raise_for_status()
    return sid


def test_the_rest_of_the_automatic_search_is_explained(stack: Stack) -> None:
    sid = rho_session(stack)
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/rho$"))
        assert "at most 6 steps" in page.inner_text("main")  # the plan, said before it starts
        page.check("input[name=mode][value=auto]")
        page.click("#run-rho")
        page.wait_for_selector("#confirm-dialog[open]")
        assert "325" in page.inner_text("#confirm-body")  # planned duration (s): 6 steps + rests
        confirm_run(page)
        assert page.is_hidden("#rho-rest")
        # step 1 (4 s), then the first rest: why, how long, what comes next
        page.wait_for_selector("#rho-rest", state="visible", timeout=60_000)
        text = page.inner_text("#rho-rest")
        assert "muscle recovers" in text and "Next: step 2 at" in text, text
        next_pw = int(re.search(r"step 2 at (\d+) µs", text).group(1))  # type: ignore[union-attr]
        assert 150 < next_pw <= 400  # above the first step (150 us for SCI)
        first = int(page.inner_text("#rho-rest-left"))
        assert 0 < first <= 60
        time.sleep(2.5)
        assert int(page.inner_text("#rho-rest-left")) < first  # it counts down
        assert "resting after step 1" in page.inner_text("#run-status")
        # a reload during the rest shows the same countdown (it comes from the bridge's samples)
        page.reload()
        page.wait_for_selector("#rho-rest", state="visible", timeout=30_000)
        assert int(page.inner_text("#rho-rest-left")) < first
        page.click("#stop-button")
        wait_run_end(page)
        assert page.is_hidden("#rho-rest")  # the search is over: no rest is announced
        assert "Stopped by the clinician" in page.inner_text("#run-metrics")
        assert not page.js_errors, page.js_errors
        browser.close()
