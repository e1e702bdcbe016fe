"""Any plant of ``nmes.plant_families`` as a device adapter (``nmes bench clinic`` uses it).

``nmes bridge --device bridge.devices.plant:plant_device --device-option plant=hill
--device-option condition=sci --device-option seed=57 --device-option later_sessions=1`` puts
individual 57 of the Hill family's SCI preset, two days after a first session, behind the
bridge: the plant is ``plant_factory(plant)(condition, seed)`` (a family name or
``MODULE:FACTORY``, docs/plant.md), then ``next_session(days)`` once per earlier session (the
bridge is started again each day, as a clinic's chair is; what the earlier sessions' runs did
to the plant within their day is not carried over, only the days). Its time follows the
runner's clock.
"""

from __future__ import annotations

from bridge.clock import Clock
from bridge.devices.loader import float_option, int_option
from bridge.drivers import Device, SimulatedDevice
from nmes.plant_families import build_plant


def plant_device(clock: Clock, plant: str = "hill", condition: str = "sci", seed: str = "0",
                 days: str = "2", later_sessions: str = "0", rest_scale: str = "1",
                 resting_angle_deg: str = "0") -> Device:
    """A virtual patient of any plant family on ``clock``.

    Parameters
    ----------
    clock : the runner's clock (the plant's time follows it).
    plant : a family (``knee``, ``hill``) or ``MODULE:FACTORY`` (``FACTORY(condition, seed)``).
    condition : ``healthy`` or ``sci``.
    seed : the individual.
    days : days between two sessions (the plant's ``next_session(days)``).
    later_sessions : sessions before this one: ``next_session(days)`` that many times.
    rest_scale : an idle gap between runs of ``dt`` s rests the plant ``rest_scale * dt`` s.
    resting_angle_deg : raw goniometer reading of the leg at rest.
    """
    knee = build_plant(plant, condition, int_option("seed", seed))
    gap_days = float_option("days", days)
    earlier = int_option("later_sessions", later_sessions)
    if gap_days <= 0 or earlier < 0:
        raise ValueError(f"options days={days!r} must be > 0 and later_sessions="
                         f"{later_sessions!r} >= 0")
    for _ in range(earlier):
        knee.next_session(gap_days)
    sim = SimulatedDevice(knee, clock,
                          resting_angle_deg=float_option("resting_angle_deg", resting_angle_deg),
                          rest_scale=float_option("rest_scale", rest_scale))
    return sim.device()
