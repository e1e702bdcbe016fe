"""``nmes bridge --device MODULE:FACTORY``: finding, configuring and refusing device adapters."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from bridge.clock import Clock, SimulatedClock
from bridge.devices.loader import (
    DeviceSpecError,
    device_names,
    find_factory,
    load_device,
    parse_options,
)
from bridge.devices.simulated import simulated_device
from bridge.drivers import Device, LatchingStopButton, SimulatedDevice
from bridge.plan import RunPlan
from bridge.safety import PlanRefusedError, SafetyConfig
from nmes_cli.bridge_cmd import within_device_limits
from nmes_cli.main import main
from tests.bridge.rig import controlled_plan

CALLS: list[dict[str, Any]] = []


class LimitedStimulator:
    """A stimulator fake with its own hard limits (as the RehaStim2 adapter declares them)."""

    max_pw_us = 300.0
    max_current_ma = 60.0

    def __init__(self) -> None:
        self.closed = 0

    def set_pw_us(self, pw_us: float) -> None: ...
    def set_current_ma(self, current_ma: float) -> None: ...
    def set_frequency_hz(self, frequency_hz: float) -> None: ...
    def stop(self) -> None: ...

    def close(self) -> None:
        self.closed += 1


def limited_device(clock: Clock, port: str, channel: str = "1") -> Device:
    """A factory of the test: records its options, refuses channel 0."""
    CALLS.append({"port": port, "channel": channel})
    if channel == "0":
        raise ValueError("channel must be 1..8")
    sim = SimulatedDevice.from_preset("healthy", 0, clock)
    return Device(LimitedStimulator(), sim, LatchingStopButton())


def not_a_device(clock: Clock) -> object:
    return object()


def test_parse_options_reads_key_value_pairs_and_refuses_the_rest() -> None:
    assert parse_options(["port=/dev/ttyUSB0", "channel=1", "empty="]) == {
        "port": "/dev/ttyUSB0", "channel": "1", "empty": ""}
    for bad in (["port"], ["=1"], ["two words=1"], ["a=1", "a=2"]):
        with pytest.raises(DeviceSpecError):
            parse_options(bad)


def test_the_simulated_knee_is_an_entry_point_and_a_module_factory() -> None:
    # a regression of pyproject.toml's entry points fails here (a venv installed before the
    # group existed needs `make install`)
    assert {"simulated", "rehastim2"} <= set(device_names()), (
        "the nmes.devices entry points are not installed: pip install -e .")
    assert find_factory("rehastim2").__name__ == "rehastim2_device"
    assert find_factory("simulated") is simulated_device
    assert find_factory("bridge.devices.simulated:simulated_device") is simulated_device
    clock = SimulatedClock()
    device = load_device("simulated", {"condition": "sci", "seed": "4"}, clock)
    assert isinstance(device.stimulator, SimulatedDevice)
    assert device.stimulator.knee.params.condition == "sci"
    same = SimulatedDevice.from_preset("sci", 4, clock)
    assert device.stimulator.knee.params == same.knee.params


@pytest.mark.parametrize(("spec", "message"), [
    ("nosuch", "no such device"),
    ("nosuch:", "not MODULE:FACTORY"),
    ("nosuch.module:factory", "cannot import 'nosuch.module'"),
    ("bridge.devices.simulated:nosuch", "has no callable 'nosuch'"),
    ("bridge.devices.simulated", "no such device"),
    ("bridge.devices.simulated:", "not MODULE:FACTORY"),
    ("tests.bridge.test_device_loader:CALLS", "no callable 'CALLS'"),
    ("tests.bridge.test_device_loader:not_a_device", "did not return a Device"),
])
def test_a_spec_that_names_no_device_factory_is_refused(spec: str, message: str) -> None:
    with pytest.raises(DeviceSpecError, match=message):
        load_device(spec, {}, SimulatedClock())


def test_options_the_factory_does_not_take_are_refused_before_it_runs() -> None:
    CALLS.clear()
    spec = "tests.bridge.test_device_loader:limited_device"
    with pytest.raises(DeviceSpecError, match="baud"):
        load_device(spec, {"port": "/dev/x", "baud": "9600"}, SimulatedClock())
    with pytest.raises(DeviceSpecError, match="port"):
        load_device(spec, {}, SimulatedClock())  # a required option missing
    assert CALLS == []
    with pytest.raises(DeviceSpecError, match=r"channel must be 1\.\.8"):
        load_device(spec, {"port": "/dev/x", "channel": "0"}, SimulatedClock())
    device = load_device(spec, {"port": "/dev/x", "channel": "2"}, SimulatedClock())
    assert CALLS[-1] == {"port": "/dev/x", "channel": "2"}
    assert isinstance(device.stimulator, LimitedStimulator)


def test_a_bad_option_value_of_the_simulated_knee_is_refused() -> None:
    with pytest.raises(DeviceSpecError, match="seed"):
        load_device("simulated", {"seed": "three"}, SimulatedClock())
    with pytest.raises(DeviceSpecError, match="preset"):
        load_device("simulated", {"condition": "elbow"}, SimulatedClock())


def test_plans_above_the_stimulators_own_limits_are_refused() -> None:
    device = limited_device(SimulatedClock(), "/dev/x")
    safety = within_device_limits(SafetyConfig(link_lost_s=None), device)
    assert (safety.pw_limit_us, safety.max_current_ma) == (300.0, 60.0)
    with pytest.raises(PlanRefusedError, match="current_ma"):
        RunPlan.from_json(controlled_plan(current_ma=80.0), safety)
    with pytest.raises(PlanRefusedError, match="pw_upper_us"):
        RunPlan.from_json(controlled_plan(current_ma=50.0, pw_upper_us=350.0), safety)
    RunPlan.from_json(controlled_plan(current_ma=50.0, pw_upper_us=250.0), safety)
    # a device without declared limits leaves the configuration as it is
    plain = SafetyConfig()
    assert within_device_limits(plain, SimulatedDevice.from_preset(
        "healthy", 0, SimulatedClock()).device()) is plain


def test_device_close_closes_each_part_once() -> None:
    stim = LimitedStimulator()
    Device(stim, SimulatedDevice.from_preset("healthy", 0, SimulatedClock()), stim).close()
    assert stim.closed == 1


BRIDGE = ["bridge", "--backend", "http://127.0.0.1:9", "--token", "t"]


def test_nmes_bridge_exits_1_when_the_hardware_cannot_be_opened(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("serial")
    args = [*BRIDGE, "--journal", str(tmp_path / "j.sqlite3"),
            "--device", "bridge.devices.hardware:rehastim2_device",
            "--device-option", f"stimulator_port={tmp_path / 'ttyUSB9'}",
            "--device-option", f"goniometer_port={tmp_path / 'ttyACM9'}"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "could not be opened" in err and "ttyUSB9" in err


@pytest.mark.parametrize(("extra", "message"), [
    ([], "no device"),
    (["--device", "nosuch.module:factory"], "cannot import"),
    (["--device", "simulated", "--simulated", "healthy"], "not both"),
    (["--device", "simulated", "--device-option", "seed"], "not KEY=VALUE"),
    (["--device", "simulated", "--device-option", "port=/dev/x"], "port"),
    (["--simulated", "healthy", "--device-option", "seed=x"], "seed"),
])
def test_nmes_bridge_exits_2_naming_a_bad_device(extra: list[str], message: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*BRIDGE, *extra]) == 2
    assert message in capsys.readouterr().err
