"""A formation whose leader is flown by someone else (issue 14): MAVSDK flies the leader (take-off, the
paper's square as a 4-waypoint mission, land) while `gcs-formation fly --external-leader` flies the two
followers of the paper scenario around it, in real time, taking the leader's state from its telemetry
(`sitl-plant --out`). Prints one JSON object: what MAVSDK saw, the station's exit, summary and log.

MAVSDK binds the UDP address it is given; run this inside a network namespace holding only loopback
(`tests/test_external_leader.py` does):

    unshare -n -- sh -c 'ip link set lo up && \
        exec python -m tests.clients.external_leader_flight SCENARIO LOG [STATION OPTION ...]'
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from typing import Any

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry

from mavlink_dialect.frames import enu_to_ned, ned_to_geodetic
from tests.clients import HURRY, print_result
from tests.clients.mavsdk_flight import ORIGIN, until
from tests.sitl_helpers import free_udp_ports, plant_process

SQUARE_ENU = [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0)]
"""The paper's leader path (SPEC 6) at 1 m, as mission waypoints (x east, y north)."""
ALT_M = 1.0
SPEED_MPS = 0.5
STATION_S = 35.0
"""The station's flight: long enough for take-off, mission and landing; then it lands the followers."""


def flight(scenario: str, log: str, out: dict[str, Any], station_options: list[str]) -> None:
    listen = free_udp_ports(1)[0]
    with plant_process([2, 3], lockstep=False, extra=["--exit-with-parent"]) as followers:
        # The station starts while the leader's plant does: it waits for the leader's telemetry to arm.
        args = [sys.executable, "-m", "gcs_formation.cli", "fly", "--scenario", scenario, "--external-leader",
                f"127.0.0.1:{listen}", "--duration", repr(STATION_S), "--json", "--progress", "--log", log,
                "--connect-timeout", "20", "--exit-with-parent", *station_options]
        for sysid, (host, port) in followers.items():
            args += ["--vehicle", f"{sysid}={host}:{port}"]
        station = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        flying = threading.Event()
        errors: list[str] = []

        def read_stderr() -> None:
            assert station.stderr is not None
            for line in station.stderr:
                if line.startswith("{") and '"flying"' in line:
                    flying.set()
                elif not line.startswith("{"):
                    errors.append(line.rstrip())

        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        try:
            with plant_process([1], lockstep=False,
                               extra=["--out", f"127.0.0.1:{listen}", "--exit-with-parent"]) as lead:
                out["station_flying"] = flying.wait(60.0)
                out["station_early_exit"] = station.poll()
                _mission(lead[1], out)
                stdout, _ = station.communicate(timeout=STATION_S + 60.0)
        finally:
            if station.poll() is None:
                station.kill()
                station.wait(10)
            reader.join(5.0)
            out["station_rc"] = station.returncode
            out["station_stderr"] = errors[-10:]
        lines = [line for line in stdout.splitlines() if line.startswith("{")]
        out["summary"] = json.loads(lines[-1]) if lines else None


def _mission(addr: tuple[str, int], out: dict[str, Any]) -> None:
    """MAVSDK: take off to ALT_M, fly the square as a mission at SPEED_MPS, land; wall times from the
    station's first flown period."""
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    t0 = time.monotonic()
    with Mavsdk(cfg) as mav:
        mav.add_any_connection(f"udpout://{addr[0]}:{addr[1]}")
        system = mav.first_autopilot(10.0)
        assert system is not None, "no autopilot"
        tel, act, mis, par = Telemetry(system), Action(system), Mission(system), Param(system)
        out["health_s"] = until(lambda: (h := tel.health()).is_armable and h.is_home_position_ok, 10.0)
        par.set_param_float("MIS_TAKEOFF_ALT", ALT_M)
        for name, value in HURRY:
            par.set_param_float(name, value)
        items = []
        for x, y in SQUARE_ENU:
            la, lo, _ = ned_to_geodetic(enu_to_ned((x, y, 0.0)), ORIGIN)
            items.append(MissionItem(latitude_deg=float(la), longitude_deg=float(lo), relative_altitude_m=ALT_M,
                                     speed_m_s=SPEED_MPS, is_fly_through=False, acceptance_radius_m=0.1,
                                     yaw_deg=float("nan"), loiter_time_s=0.0))
        mis.upload_mission(MissionPlan(items))
        act.arm()
        act.takeoff()
        out["takeoff_s"] = until(lambda: tel.flight_mode().name == "HOLD" and tel.in_air(), 20.0)
        time.sleep(1.0)
        mis.start_mission()
        out["mission_mode"] = until(lambda: tel.flight_mode().name == "MISSION", 3.0) is not None
        out["mission_s"] = until(lambda: bool(mis.is_mission_finished()), 60.0, 0.05)
        time.sleep(1.0)
        act.land()
        out["landed_disarmed_s"] = until(lambda: not tel.armed(), 40.0)
        out["leader_done_s"] = time.monotonic() - t0


def main() -> None:
    print_result(lambda out: flight(sys.argv[1], sys.argv[2], out, sys.argv[3:]))


if __name__ == "__main__":
    main()
