"""The whole bridge on emulated hardware: ``nmes bridge --device rehastim2`` (a subprocess, as in
the clinic) against the real backend, an emulated RehaStim2 and an emulated goniometer fed by
a virtual knee that the emulated stimulator's pulses drive; controlled runs at 200 Hz on the
real clock.

Shown end to end: a run completes with every frame valid and the device getting the PWs the
bridge recorded; a frozen angle, a lost backend link, an electrode error of the device, the
patient's button and SIGTERM each stop the run, and the device stops stimulating; a pulled
stimulator cable ends the run ``stimulator_lost`` (the device's watchdog ends the pulses), and
once the cable is back the next run works. Asserts
behaviour, never wall-clock times.
"""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from nmes.plant import VirtualKnee
from tests.bridge.emulators import EmulatedChair
from tests.bridge.live_backend import LiveBackend
from tests.bridge.test_backend_integration import wait_for_samples
from tests.bridge.test_rehastim import wait_for
from tests.support.processes import nmes

pytestmark = pytest.mark.slow
pytest.importorskip("serial")


@pytest.fixture
def chair(tmp_path: Path) -> Iterator[EmulatedChair]:
    # the stimulator behind a by-id style link, which a replugged cable brings back
    c = EmulatedChair(VirtualKnee.from_preset("healthy", 3),
                      stim_link=str(tmp_path / "usb-Hasomed_RehaStim2-if00-port0"))
    yield c
    c.close()


def hardware_bridge(backend: LiveBackend, chair: EmulatedChair,
                    journal: Path) -> subprocess.Popen[bytes]:
    """``nmes bridge --device`` on the emulated ports (module path: any installed metadata),
    process ``bridge`` of the backend's supervisor (stopped with it)."""
    return backend.processes.start("bridge", nmes(
        "bridge", "--backend", backend.url,
         "--token", backend.token, "--journal", str(journal),
         "--device", "bridge.devices.hardware:rehastim2_device",
         "--device-option", f"stimulator_port={chair.stim.port}",
         "--device-option", f"goniometer_port={chair.gonio.port}",
         "--device-option", "button=goniometer",
         # the emulators share the GIL of this loaded test process: a 50 ms gap between two
         # lines happens here, not on a microcontroller (angle_missing is tested in units)
         "--device-option", "stale_s=0.5",
         # a slow answer of a loaded backend is not a lost link; the timing rules at their
         # widest (the emulators share this process's GIL)
         "--link-lost-s", "3", "--max-pw-hold-ms", "250"))


def journaled_pw_us(journal: Path, run_id: int) -> list[float]:
    """Every PW the bridge recorded for the run."""
    with sqlite3.connect(journal) as db:
        rows = db.execute("SELECT body FROM chunks WHERE run_id=? ORDER BY seq", (run_id,))
        return [pw for (body,) in rows for pw in json.loads(body)["pw_us"]]


def finished(backend: LiveBackend, run_id: int) -> dict[str, object]:
    print(f"{time.strftime('%X')} waiting for run {run_id} to finish", flush=True)
    assert backend.wait_status(run_id, ("completed", "stopped"), 60) in ("completed", "stopped")
    return backend.run(run_id)


def stops_stimulating(chair: EmulatedChair) -> bool:
    stopped = wait_for(lambda: not chair.stim.stimulating(), 20.0)
    print(f"{time.strftime('%X')} stimulation stopped: {stopped}", flush=True)
    return stopped


def test_controlled_runs_on_emulated_hardware_and_every_stop(
        backend: LiveBackend, chair: EmulatedChair, tmp_path: Path) -> None:
    journal = tmp_path / "journal.sqlite3"
    hardware_bridge(backend, chair, journal)
    try:
        # 1. a complete controlled run at 200 Hz
        run_id = backend.plan_controlled(5.0)
        assert finished(backend, run_id)["status"] == "completed"
        row = backend.run(run_id)
        assert 0 < int(row["n_samples"]) <= 1000
        recorded = journaled_pw_us(journal, run_id)
        sent = [u.pw_us for u in chair.stim.updates]
        assert max(recorded) > 100 and max(sent) > 100  # the knee was stimulated
        # the device received the PWs the bridge recorded (whole us; < 20 us goes as 0; PW 0
        # also when armed), then the stop command
        recorded_us = {int(pw) if pw >= 20 else 0 for pw in recorded}
        assert set(sent) <= recorded_us | {0}
        assert max(sent) <= 250
        # the run's current with every pulse, current 0 with every PW 0 (a pause, the stop)
        assert {u.current_ma for u in chair.stim.updates if u.pw_us > 0} == {80}
        assert {u.current_ma for u in chair.stim.updates if u.pw_us == 0} == {0}
        assert chair.stim.frequency_hz == pytest.approx(25.0)
        assert not chair.stim.stimulating() and chair.stim.stops == 1  # the end (confirmed)
        assert max(abs(a) for a in backend.samples_t_s(run_id)) > 0  # samples stored

        # 2. the goniometer freezes mid-run: angle_frozen, stimulation off
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        chair.freeze()
        assert finished(backend, run_id)["stop_cause"] == "angle_frozen"
        assert stops_stimulating(chair)
        chair.frozen_deg = None

        # 3. the backend goes away mid-run: link_lost, stimulation off, data kept
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        backend.kill()
        assert stops_stimulating(chair)
        backend.start()
        assert finished(backend, run_id)["stop_cause"] == "link_lost"

        # 4. an electrode comes off: the device stops, the bridge ends the run and says why
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        chair.stim.stimulation_error(-2)
        assert finished(backend, run_id)["stop_cause"] == "electrode_error"
        assert stops_stimulating(chair)
        assert chair.stim.watchdog_expired == 0  # so far the bridge stopped it, not the device

        # 5. the stimulator's USB cable is pulled mid-run: the run ends stimulator_lost, the
        # device's watchdog ends the pulses, the bridge stays up
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        pulled_s = time.monotonic()
        chair.stim.unplug()
        assert finished(backend, run_id)["stop_cause"] == "stimulator_lost"
        assert wait_for(lambda: chair.stim.watchdog_expired == 1, 20.0)
        last = chair.stim.last_pulse_s()
        assert last is not None and last - pulled_s <= 1.5

        # 6. the cable back at the same path: the next run works
        chair.stim.replug()
        run_id = backend.plan_controlled(3.0)
        assert finished(backend, run_id)["status"] == "completed"
        assert max(journaled_pw_us(journal, run_id)) > 0

        # 7. the patient presses the button wired to the goniometer (latched: the last run)
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        chair.press_button()
        assert finished(backend, run_id)["stop_cause"] == "patient_button"
        assert stops_stimulating(chair)
    finally:
        assert backend.processes.stop("bridge", signal.SIGTERM, timeout_s=60) == 0, \
            backend.processes.log("bridge")
    assert not chair.stim.stimulating()
    assert chair.stim.violations == []  # every frame of the whole session was valid
    assert chair.stim.watchdog_expired == 1  # only the pulled cable's


def test_sigterm_mid_run_stops_the_device_and_the_bridge_exits(
        backend: LiveBackend, chair: EmulatedChair, tmp_path: Path) -> None:
    bridge = hardware_bridge(backend, chair, tmp_path / "journal.sqlite3")
    try:
        run_id = backend.plan_controlled(30.0)
        wait_for_samples(backend, run_id, 400)
        assert chair.stim.stimulating() or wait_for(chair.stim.stimulating)
        bridge.send_signal(signal.SIGTERM)  # the bridge alone, as systemd's stop would
        assert bridge.wait(60) == 0
        assert not chair.stim.stimulating() and chair.stim.watchdog_expired == 0
        row = finished(backend, run_id)
        assert row["status"] == "stopped"
        # the device API has no bridge_shutdown yet: the bridge then reports bridge_error
        assert row["stop_cause"] in ("bridge_shutdown", "bridge_error")
    finally:
        backend.processes.stop("bridge")
    assert chair.stim.violations == []
