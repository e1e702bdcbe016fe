"""The demo's 60 s runs complete on a loaded machine (issue 13: timing rules that match risk).

A healthy simulated bridge as `nmes demo` starts it (default safety rules, SCHED_FIFO when the
system allows it), two CPU-burning processes beside this tier's other load, and two 60 s
controlled runs started from the browser: both must complete. The old rule (5 missed deadlines
within 1 s) stopped 4 of 5 such runs on a loaded 2-core PC.

On a virtual machine whose host caps its CPU time, the host stops every virtual CPU at once
when the machine is over its share (ftrace on this test's VM: the timers of both CPUs fire
together 10-20 ms late, in step with the steal counters of /proc/stat, and under steady
overload once every 100 ms at the same phase). A stop then is the hold rule doing its job (the
PW really stood that long), not a fault of the bridge: a run that stopped with
``deadline_missed`` while the stall's account shows the steal time covering the held PW makes
the test an expected failure that says so; any other stop fails it (issue 13, Outcome 4).
Such an account came in the fresh-clone run of 2026-12-23 (main at d91b5af, the machine loaded
beyond the suite by three studies): PW held 103 ms, the tick woke 98 ms late, 100 ms stolen by
the hypervisor on all CPUs in the 434 ms around it. Until then the test was marked as an
expected failure as a whole; now only a stop the host explains is one.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import pytest

from backend.services.run_text import host_froze
from tests.browser.stack import (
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
from tests.support.processes import Processes

pytestmark = [pytest.mark.browser, pytest.mark.slow]
playwright_api = pytest.importorskip("playwright.sync_api")
BURNERS = 2
BURN = "import time\nend = time.monotonic() + 600\nwhile time.monotonic() < end: pass\n"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Server + the healthy simulated bridge of the demo (no worker: no job is needed)."""
    yield from running_stack(tmp_path_factory, "load-stack", bridge="healthy")


@pytest.fixture
def cpu_load(processes: Processes) -> list[subprocess.Popen[bytes]]:
    """Processes that burn a core each (at most 10 min), ended after the test."""
    return [processes.start(f"burner{i}", [sys.executable, "-c", BURN])
            for i in range(BURNERS)]


def test_two_60_s_runs_complete_while_the_machine_is_loaded(stack: Stack, cpu_load: Any) -> None:
    _, sid = controlled_session(stack, code="LOAD1", condition="healthy")
    client = api_client(stack, "clin_a")
    with playwright_api.sync_playwright() as p:
        browser = launch_browser(p)
        page = new_page(browser)
        login(page, stack, "clin_a")
        page.goto(f"{stack.url}/sessions/{sid}")
        page.wait_for_url(re.compile(r".*/controlled$"))
        ran = []
        for _ in range(2):
            if page.is_visible("#skip-rest"):
                page.click("#skip-rest")
            page.click("#run-sine-empirical")
            confirm_run(page)
            wait_run_end(page)
            runs = client.get(f"/api/v1/sessions/{sid}/runs").json()
            ran.append(runs[-1])
        browser.close()
    assert all(p.poll() is None for p in cpu_load), "the load ended before the runs"
    frozen = []
    for run in ran:
        timing = run["timing"] or {}
        print(f"run {run['id']}: {run['status']} ({run['stop_cause']}), "
              f"{run['n_samples']} samples, missed deadlines {timing.get('missed_deadlines')}, "
              f"jitter p99 {timing.get('jitter_ms')} ms; {run['stop_detail'] or ''}")
        assert run["duration_s"] == 60.0
        if run["stop_cause"] == "deadline_missed" and host_froze(timing.get("stall")):
            frozen.append(run)  # the hypervisor stopped the machine, not the bridge its loop
            continue
        assert run["status"] == "completed" and run["complete"], run
    sched = [line for line in stack.log("bridge").splitlines() if "real-time scheduling" in line]
    assert sched, "the bridge does not say whether it runs under SCHED_FIFO"
    print(sched[0])
    if frozen:
        pytest.xfail("the host of this virtual machine stopped it while the PW was held: "
                     + " / ".join(str(r["stop_detail"]) for r in frozen))
