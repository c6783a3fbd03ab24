"""A real-time `sitl-plant` flown by MAVProxy with its default settings (console only: no map, no
graphical console), its commands typed on its standard input: the parameter list, `param set`, the
true mode, `mode` changes, `arm throttle`, `takeoff`, `wp load` of a mission and `mode MISSION` (PX4's
AUTO) flying it. Prints one JSON object of what it saw (the test asserts).

The plant streams its telemetry at 50 Hz (`--telemetry-rate`), not every 2 ms control period: at 500 Hz
of three messages MAVProxy (pure Python, one thread) takes a whole core of a shared 2-core machine and
still falls behind, its socket buffer dropping datagrams (a MISSION_REQUEST_INT, a COMMAND_ACK, a
MISSION_ITEM_REACHED: a mission upload that never ends, a waypoint missing from the telemetry log).

MAVProxy's `udpout` master binds an ephemeral port on every address; run this inside a network
namespace holding only loopback (`tests/test_third_party_clients.py` does):

    unshare -n -- sh -c 'ip link set lo up && exec python -m tests.clients.mavproxy_flight'

`tests/test_third_party_clients.py::test_mavproxy_flies_the_vehicle` asserts what it prints. Set
SKEIN_CLIENT_ECHO=1 to see MAVProxy's console on stderr as it comes.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mavlink_dialect.frames import GeoOrigin, ned_to_geodetic
from tests.clients import HURRY, print_result
from tests.sitl_helpers import plant_process

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
POINTS = [(3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (0.0, 0.0)]
"""The mission's waypoints (north, east, m), 3 m over home."""


class Console:
    """MAVProxy's output, line by line with arrival times, and its input."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: list[tuple[float, str]] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self.lock:
                self.lines.append((time.monotonic(), line.rstrip()))
            if os.environ.get("SKEIN_CLIENT_ECHO"):
                print(f"{time.monotonic():.2f} {line.rstrip()}", file=sys.stderr, flush=True)

    def send(self, command: str) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return time.monotonic()

    def wait(self, pattern: str, timeout_s: float, since: float = 0.0) -> float | None:
        """When a line matching `pattern` arrived after `since`, None if none within `timeout_s`."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self.lock:
                for t, line in self.lines:
                    if t >= since and rx.search(line):
                        return t
            time.sleep(0.05)
        return None

    def text(self) -> list[str]:
        with self.lock:
            return [line for _, line in self.lines]


def mission_file(path: Path) -> None:
    rows = ["QGC WPL 110"]
    for seq, (n, e) in enumerate(POINTS):
        lat, lon, _ = ned_to_geodetic((n, e, 0.0), ORIGIN)
        rows.append(f"{seq}\t0\t3\t16\t0\t0.5\t0\t0\t{lat:.8f}\t{lon:.8f}\t3.0\t1")
    path.write_text("\n".join(rows) + "\n")


def tlog_facts(tlog: Path) -> dict[str, Any]:
    """What MAVProxy's own telemetry log holds: the heights after the takeoff, the waypoints the
    vehicle reported reached (MISSION_ITEM_REACHED) and how close it came to each."""
    import mavlink_dialect

    conn = mavlink_dialect.mavlink_connection(str(tlog), source_system=255)
    reached: list[int] = []
    closest = [float("inf")] * len(POINTS)
    max_alt = 0.0
    while (m := conn.recv_match(type=["MISSION_ITEM_REACHED", "LOCAL_POSITION_NED"])) is not None:
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(int(m.seq))
        else:
            max_alt = max(max_alt, -float(m.z))
            for i, (n, e) in enumerate(POINTS):
                closest[i] = min(closest[i], ((m.x - n) ** 2 + (m.y - e) ** 2 + (-m.z - 3.0) ** 2) ** 0.5)
    return {"reached_seqs": reached, "closest_m": closest, "max_alt_m": max_alt}


def flight(out: dict[str, Any], tmp: Path) -> None:
    exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    with plant_process([1], lockstep=False, extra=["--telemetry-rate", "50"]) as addrs:  # see above
        host, port = addrs[1]
        mission = tmp / "square.txt"
        mission_file(mission)
        proc = subprocess.Popen([sys.executable, exe, f"--master=udpout:{host}:{port}", "--state-basedir",
                                 str(tmp)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, cwd=tmp, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        con = Console(proc)
        try:
            t0 = time.monotonic()
            hb = con.wait(r"Detected vehicle", 20.0)
            if hb is None:
                raise RuntimeError("MAVProxy saw no vehicle in 20 s")
            out["connected_s"] = hb - t0
            got = con.wait(r"Received \d+ parameters", 10.0)
            out["params_s"] = None if got is None else got - hb
            out["mode_seen"] = con.wait(r"^LOITER> |Mode LOITER", 5.0) is not None
            # MAVProxy sends a set from its idle task; a `param fetch` after it shows the value in
            # force. Recorded.
            for name, value in HURRY:
                con.send(f"param set {name} {value}")
            time.sleep(0.2)
            for name, value in HURRY:
                out[f"param_{name}"] = any(
                    con.wait(rf"^{name} = {value:.7f}$", 1.0, con.send(f"param fetch {name}")) is not None
                    for _ in range(2))
            # `mode NAME` on any PX4 vehicle: MAVProxy 1.8.75 hands pymavlink PX4's (base, main, sub)
            # tuple where one number belongs, and fails before sending ("required argument is not a
            # float"); recorded, not asserted. The modes are set with DO_SET_MODE by MAVProxy's `long`.
            t = con.send("mode POSCTL")
            con.wait(r"AP: mode POSCTL|ERROR in command", 2.0, t)  # MAVProxy's own error: no more to wait for
            out["mode_name_command"] = con.wait(r"AP: mode POSCTL", 0.1, t) is not None
            for mode, (main, sub) in (("POSCTL", (3, 0)), ("LOITER", (4, 3))):
                t = con.send(f"long DO_SET_MODE 1 {main} {sub}")
                out[f"mode_{mode}"] = con.wait(rf"AP: mode {mode}\b", 5.0, t) is not None
                out[f"prompt_{mode}"] = con.wait(rf"^{mode}> ", 5.0, t) is not None
            t = con.send("arm throttle")
            out["armed"] = con.wait(r"AP: armed", 5.0, t) is not None
            t = con.send("takeoff 2.5")
            out["takeoff"] = con.wait(r"AP: mode TAKEOFF", 5.0, t) is not None
            # PX4: TAKEOFF ends in LOITER (AUTO.LOITER) at the takeoff height.
            done = con.wait(r"Mode LOITER", 30.0, t + 0.1)
            out["takeoff_done_s"] = None if done is None else done - t
            t = con.send(f"wp load {mission}")
            out["wp_loaded"] = con.wait(r"Sent all \d+ waypoints", 10.0, t) is not None
            out["wp_acked"] = con.wait(r"MISSION_ACK: TYPE_MISSION: ACCEPTED", 10.0, t) is not None
            t = con.send("long DO_SET_MODE 1 4 4")  # AUTO.MISSION
            out["mission_mode"] = con.wait(r"AP: mode MISSION", 5.0, t) is not None
            # MAVProxy says "waypoint N" as MISSION_CURRENT moves on; the last one is reached when
            # the vehicle reports it (in its telemetry log, read below).
            out["current_seen"] = [con.wait(rf"^waypoint {seq}$", 40.0, t) is not None for seq in range(1, len(POINTS))]
            time.sleep(0.5)
            end = time.monotonic() + 30.0
            while time.monotonic() < end and len(tlog_facts(tmp / "mav.tlog")["reached_seqs"]) < len(POINTS):
                time.sleep(0.5)
            t = con.send("long DO_SET_MODE 1 4 6")  # AUTO.LAND
            out["land_mode"] = con.wait(r"AP: mode LAND", 5.0, t) is not None
            out["disarmed"] = con.wait(r"AP: disarmed", 40.0, t) is not None
            text = con.text()
            out["warnings"] = [line for line in text if re.search(r"fence|battery|low volt", line, re.IGNORECASE)]
            out["tail"] = text[-15:]
        finally:
            # The end of its input stops MAVProxy (SIGTERM would wait for a line typed), unless its log
            # writer is still draining what arrives: then it is killed (what it wrote stays written).
            try:
                assert proc.stdin is not None
                proc.stdin.close()
            except OSError:  # it has gone already
                pass
            try:
                proc.wait(1)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        out.update(tlog_facts(tmp / "mav.tlog"))


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        print_result(lambda out: flight(out, Path(tmp)))


if __name__ == "__main__":
    main()
