"""A stop by a safety rule of the bridge, in chromium: explained in words with what to do next
on the step page (banner and run table, also after a reload) and in the patient's history;
the step page keeps working (issue 13: a rho step that ended early made the page answer 500).

The simulated SCI bridge runs with a safe range of -30..20 deg, so a 4 s rho step at 330 us
(about 35 deg) is stopped by the rule ``angle_out_of_range``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest

from tests.browser.stack import (
    FLOW_BRIDGE_ARGS,
    Stack,
    api_client,
    confirm_run,
    launch_browser,
    login,
    new_page,
    running_stack,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")
WORDS = "Stopped for safety: the knee left the safe range of angles."
NEXT = "lower the PW upper bound before repeating"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Server + simulated SCI bridge with a narrow safe range (no worker); the hold rule at
    the bridge's largest limit, as for the flows (``FLOW_BRIDGE_ARGS``): the rule this test
    needs is the angle's, and in a fresh-clone run of 2026-12-23 a 100 ms freeze of the VM
    by its host (the stall's account: 100 ms stolen, all CPUs) stopped the step first."""
    yield from running_stack(tmp_path_factory, "safety-stack", bridge="sci",
                             bridge_args=("--safe-range-deg", "-30", "20", *FLOW_BRIDGE_ARGS))


def test_a_safety_stop_is_explained_everywhere(stack: Stack) -> None:
    c = api_client(stack, "clin_a")
    pid = c.post("/api/v1/patients", json={"code": "SAFE1", "condition": "sci"}).json()["id"]
    sid = c.post(f"/api/v1/patients/{pid}/sessions", json={}).json()["id"]
    c.post(f"/api/v1/sessions/{sid}/setup", json={
        "current_ma": 120, "resting_angle_deg": 0, "device_id": stack.ids["device"]}
    ).raise_for_status()
    c.post(f"/api/v1/sessions/{sid}/motor-point",
           json={"description": "test spot"}).raise_for_status()
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/rho$"))
        page.fill("#pw_us", "330")
        page.click("#run-rho")
        confirm_run(page)
        # the step page reloads after a rho test (the server recomputes the points): the
        # reloaded page still answers and says why the step ended, with what to do next
        page.wait_for_selector("#last-run-stop", timeout=60_000)
        run = c.get(f"/api/v1/sessions/{sid}/runs").json()[-1]
        assert run["status"] == "stopped" and run["stop_cause"] == "angle_out_of_range", run
        banner = page.inner_text("#last-run-stop")
        assert WORDS in banner and NEXT in banner, banner
        row = page.inner_text("#rho-table")
        assert WORDS in row and "incomplete, not counted" in row, row
        resp = page.reload()
        assert resp is not None and resp.status == 200
        assert WORDS in page.inner_text("#last-run-stop")  # it survives the reload

        page.goto(f"{stack.url}/patients/{pid}/history")
        # the page opens at the progress chart; the per-session detail is folded
        for fold in page.locator("details.fold > summary").all():
            fold.click()
        assert WORDS in page.inner_text("main")
        assert not page.js_errors, page.js_errors
        browser.close()
