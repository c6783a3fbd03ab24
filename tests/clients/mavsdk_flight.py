"""A real-time `sitl-plant` flown by MAVSDK (the native binding, `pip install mavsdk`, no server
process): health, flight mode, takeoff, go-to, land and auto-disarm, offboard velocity and position
setpoints, a 4-waypoint mission, parameters. Prints one JSON object of what it saw (the test asserts).

MAVSDK binds the UDP address it is given (udpin://0.0.0.0:14540 by default); run this inside a
network namespace holding only loopback (`tests/test_mavsdk.py` does):

    unshare -n -- sh -c 'ip link set lo up && exec python -m tests.clients.mavsdk_flight'
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry

from mavlink_dialect.frames import GeoOrigin, ned_to_geodetic
from tests.clients import HURRY, print_result
from tests.sitl_helpers import plant_process

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)


def until(pred: Callable[[], bool], timeout_s: float, every_s: float = 0.05) -> float | None:
    """Seconds until `pred()` held, None if it did not within `timeout_s`."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            if pred():
                return time.monotonic() - t0
        except Exception:  # a getter with no value yet
            pass
        time.sleep(every_s)
    return None


def flight(out: dict[str, Any]) -> None:
    with plant_process([1], lockstep=False) as addrs:
        host, port = addrs[1]
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        with Mavsdk(cfg) as mav:
            mav.add_any_connection(f"udpout://{host}:{port}")
            system = mav.first_autopilot(10.0)
            assert system is not None, "no autopilot"
            t0 = time.monotonic()
            tel, act, off, mis, par = (Telemetry(system), Action(system), Offboard(system), Mission(system),
                                       Param(system))
            out["health_s"] = until(lambda: (h := tel.health()).is_armable and h.is_global_position_ok
                                    and h.is_home_position_ok, 10.0)
            out["health_since_connect_s"] = time.monotonic() - t0
            out["health"] = {k: v for k, v in vars(tel.health()).items() if k.startswith("is_")}
            out["mode_before"] = tel.flight_mode().name
            # Parameters: read, set, and a refused set answered at once.
            out["hover"] = par.get_param_float("MPC_THR_HOVER")
            par.set_param_float("MIS_TAKEOFF_ALT", 2.5)
            out["takeoff_alt"] = par.get_param_float("MIS_TAKEOFF_ALT")
            t = time.monotonic()
            try:
                par.set_param_float("MPC_XY_CRUISE", 1e9)
                out["refused"] = "accepted"
            except Exception as exc:
                out["refused"] = type(exc).__name__
            out["refused_s"] = time.monotonic() - t
            for name, value in HURRY:
                par.set_param_float(name, value)
            # Takeoff, go-to, land, auto-disarm.
            act.arm()
            act.takeoff()
            out["takeoff_s"] = until(lambda: tel.flight_mode().name == "HOLD" and tel.in_air(), 20.0)
            time.sleep(0.5)
            out["takeoff_alt_m"] = tel.position().relative_altitude_m
            home = tel.home()
            lat, lon, _ = ned_to_geodetic((1.8, 2.4, -2.5), ORIGIN)
            act.goto_location(float(lat), float(lon), home.absolute_altitude_m + 2.5, 0.0)

            def dist() -> float:
                pv = tel.position_velocity_ned().position
                return math.hypot(pv.north_m - 1.8, pv.east_m - 2.4)

            out["goto_s"] = until(lambda: dist() < 0.2, 20.0)
            time.sleep(0.5)
            out["goto_err_m"] = dist()
            # Offboard: velocity, then position setpoints.
            off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            off.start()
            out["offboard_mode"] = until(lambda: tel.flight_mode().name == "OFFBOARD", 2.0) is not None
            off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            time.sleep(2.0)
            v = tel.position_velocity_ned().velocity
            out["offboard_vel"] = [v.north_m_s, v.east_m_s, v.down_m_s]
            off.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
            out["offboard_pos_s"] = until(lambda: math.dist(
                [(p := tel.position_velocity_ned().position).north_m, p.east_m, p.down_m], [0.0, 0.0, -3.0]) < 0.2,
                20.0)
            off.stop()
            # Mission: 4 waypoints, uploaded, downloaded equal, flown.
            pts = [(3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (0.0, 0.0)]
            items = []
            for n, e in pts:
                la, lo, _ = ned_to_geodetic((n, e, 0.0), ORIGIN)
                items.append(MissionItem(latitude_deg=float(la), longitude_deg=float(lo), relative_altitude_m=3.0,
                                         speed_m_s=3.0, is_fly_through=False, acceptance_radius_m=0.5,
                                         yaw_deg=float("nan"), loiter_time_s=0.0))
            mis.upload_mission(MissionPlan(items))
            back = mis.download_mission()
            out["mission_equal"] = all(
                abs(a.latitude_deg - b.latitude_deg) < 1e-7 and abs(a.longitude_deg - b.longitude_deg) < 1e-7
                and abs(a.relative_altitude_m - b.relative_altitude_m) < 0.01
                for a, b in zip(items, back.mission_items, strict=True)) and len(back.mission_items) == 4
            mis.start_mission()
            out["mission_mode"] = until(lambda: tel.flight_mode().name == "MISSION", 3.0) is not None
            closest = [math.inf] * len(pts)

            def finished() -> bool:
                p = tel.position_velocity_ned().position
                for k, (n, e) in enumerate(pts):
                    closest[k] = min(closest[k], math.dist((p.north_m, p.east_m, p.down_m), (n, e, -3.0)))
                return bool(mis.is_mission_finished())

            out["mission_s"] = until(finished, 60.0, 0.02)
            out["mission_closest_m"] = closest
            out["mission_progress"] = [(p := mis.mission_progress()).current, p.total]
            act.land()
            out["landed_disarmed_s"] = until(lambda: not tel.armed(), 40.0)


def main() -> None:
    print_result(flight)


if __name__ == "__main__":
    main()
