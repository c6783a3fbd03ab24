"""Real third-party clients fly a real `sitl-plant` (the `test` extra installs them): MAVSDK (the
native binding) and MAVProxy. Each client that binds more than loopback runs in a network namespace
of its own holding only loopback (`unshare -n`), with the plant inside it too; every process is
stopped in every outcome (the namespace's processes die with its shell's timeout)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from tests.sitl_helpers import in_loopback_namespace


@pytest.mark.slow
def test_mavsdk_flies_the_vehicle() -> None:
    pytest.importorskip("mavsdk")
    r = in_loopback_namespace("tests.clients.mavsdk_flight", 240.0)
    assert r["health_s"] is not None and r["health_since_connect_s"] < 5.0, r["health"]
    assert all(r["health"].values()), r["health"]
    assert r["mode_before"] == "HOLD"  # PX4's AUTO.LOITER, as MAVSDK names it
    # Parameters: read, set, a refused set answered at once.
    assert r["hover"] == pytest.approx(0.5, abs=0.01) and r["takeoff_alt"] == pytest.approx(2.5)
    assert r["refused"] != "accepted" and r["refused_s"] < 0.5
    # Takeoff to 2.5 m, go-to a point 3 m away, offboard velocity and position setpoints.
    assert r["takeoff_s"] is not None and r["takeoff_alt_m"] == pytest.approx(2.5, abs=0.2)
    assert r["goto_s"] is not None and r["goto_err_m"] < 0.3
    assert r["offboard_mode"]
    assert r["offboard_vel"] == pytest.approx([1.0, 0.0, 0.0], abs=0.15)
    assert r["offboard_pos_s"] is not None
    # A 4-waypoint mission: downloaded equal, flown (each reached within its acceptance radius).
    assert r["mission_equal"] and r["mission_mode"]
    assert r["mission_s"] is not None and r["mission_progress"] == [4, 4]
    assert max(r["mission_closest_m"]) < 0.5, r["mission_closest_m"]
    # Land and auto-disarm.
    assert r["landed_disarmed_s"] is not None


@pytest.mark.slow
@pytest.mark.alone
def test_mavproxy_flies_the_vehicle() -> None:
    """MAVProxy with its default settings (console only): the parameter list within 3 s of seeing
    the vehicle, the true PX4 mode in its prompt, mode changes, `arm throttle`, `takeoff`, `wp load`
    of a 4-waypoint mission flown in MISSION mode (each waypoint reached, by the vehicle's own
    MISSION_ITEM_REACHED in MAVProxy's telemetry log), land and auto-disarm; no fence or battery
    warning on its console."""
    if shutil.which("mavproxy.py") is None and not (Path(sys.executable).parent / "mavproxy.py").exists():
        pytest.skip("MAVProxy is not installed (the test extra installs it)")
    r = in_loopback_namespace("tests.clients.mavproxy_flight", 300.0)
    assert r["params_s"] is not None and r["params_s"] < 3.0, r
    assert r["mode_seen"], r["tail"]  # PX4's AUTO.LOITER at rest, as MAVProxy names it
    for mode in ("POSCTL", "LOITER"):
        assert r[f"mode_{mode}"] and r[f"prompt_{mode}"], (mode, r["tail"])
    assert r["armed"] and r["takeoff"], r["tail"]
    assert r["takeoff_done_s"] is not None, r["tail"]
    assert r["max_alt_m"] == pytest.approx(3.0, abs=0.3)  # 2.5 m takeoff, then the mission's 3 m
    assert r["wp_loaded"] and r["wp_acked"] and r["mission_mode"], r["tail"]
    assert all(r["current_seen"]), r["tail"]
    assert r["reached_seqs"] == [0, 1, 2, 3], r["reached_seqs"]
    assert max(r["closest_m"]) < 0.5, r["closest_m"]
    assert r["land_mode"] and r["disarmed"], r["tail"]
    assert r["warnings"] == [], r["warnings"]
