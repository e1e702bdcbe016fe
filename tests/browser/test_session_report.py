"""A session on paper and after logout, in chromium: the rating of a run and of the session,
the printable report (printed to PDF), and Back after logout shows nothing of the patient."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.browser.stack import (
    Stack,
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
    """Server + simulated SCI bridge (no worker: no job is needed)."""
    yield from running_stack(tmp_path_factory, "report-stack", bridge="sci")


def test_rated_session_prints_and_back_after_logout_shows_nothing(
        stack: Stack, tmp_path: Path) -> None:
    patient_id, sid = controlled_session(stack, code="REP1")
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/controlled$"))
        assert page.is_visible("#patient-guide")  # what to do with the patient
        page.click("#run-sine-empirical")
        confirm_run(page)
        page.wait_for_function("document.querySelector('#run-progress').value > 8",
                               timeout=30_000)
        page.click("#stop-button")
        wait_run_end(page)
        run_id = page.evaluate("window.__nmesStop").get("runId")
        page.select_option(f"#comfort-run-{run_id}", "4")
        page.fill(f"#notes-run-{run_id}", "tingling under the upper electrode")
        page.click(f"#feedback-run-{run_id} button[type=submit]")
        page.wait_for_selector(f"#feedback-run-{run_id} .saved:has-text('Saved')")
        page.select_option(f"#comfort-session-{sid}", "2")
        page.fill(f"#notes-session-{sid}", "patient tired after the night shift")
        page.click(f"#feedback-session-{sid} button[type=submit]")
        page.wait_for_selector(f"#feedback-session-{sid} .saved:has-text('Saved')")

        page.goto(f"{stack.url}/sessions/{sid}/report")
        page.wait_for_function("window.__nmesReportReady === true", timeout=30_000)
        text = page.inner_text("main")
        assert "patient tired after the night shift" in text
        assert "tingling under the upper electrode" in text
        assert "Stopped by the clinician" in text and "no: incomplete" in text
        assert page.locator(".report-plot .main-svg").count() >= 2  # identification + run
        page.emulate_media(media="print")
        assert page.is_hidden("header.top") and page.is_hidden("#print-report")
        pdf = tmp_path / "report.pdf"
        page.pdf(path=str(pdf), format="A4", print_background=True)
        data = pdf.read_bytes()
        assert data.startswith(b"%PDF") and len(data) > 20_000
        pages = data.count(b"/Type /Page") - data.count(b"/Type /Pages")
        print(f"report: {len(data)} bytes, {pages} pages")
        page.emulate_media(media="screen")

        page.goto(f"{stack.url}/patients/{patient_id}")
        assert "REP1" in page.inner_text("main")
        page.click("#logout")
        page.wait_for_url(re.compile(r".*/login"))
        page.go_back()  # the patient's page must not come back from the browser's cache
        page.wait_for_load_state("load")
        assert "REP1" not in page.inner_text("body")
        assert page.is_visible("input[name=password], #password")
        assert not page.js_errors
        browser.close()
