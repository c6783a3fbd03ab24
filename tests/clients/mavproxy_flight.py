"""A real-time `sitl-plant` flown by MAVProxy with its default settings (console only: no map, no
graphical console), its commands typed on its standard input: the parameter list, the true mode,
`mode` changes, `arm throttle`, `takeoff`, `wp load` of a mission and `mode MISSION` (PX4's AUTO)
flying it. Prints one JSON object of what it saw (the test asserts).

MAVProxy's `udpout` master binds an ephemeral port on every address; run this inside a network
namespace holding only loopback (`tests/test_third_party_clients.py` does):

    unshare -n -- sh -c 'ip link set lo up && exec python -m tests.clients.mavproxy_flight'

Not yet asserted by a test: on a loaded machine (the plant reporting "overload") the takeoff and the
mission were not seen through; the parameter list (under 3 s), the true mode in the prompt, mode
changes, arming, the takeoff command, `wp load` and the absence of fence and battery warnings were.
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
from tests.clients import print_result
from tests.sitl_helpers import plant_process

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
POINTS = [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0)]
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


def flight(out: dict[str, Any], tmp: Path) -> None:
    exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    with plant_process([1], lockstep=False) as addrs:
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
            hb = con.wait(r"Detected vehicle|online system|Received \d+ parameters", 20.0)
            out["connected_s"] = None if hb is None else hb - t0
            got = con.wait(r"Received \d+ parameters", 20.0)
            out["params_s"] = None if got is None or hb is None else got - hb
            out["mode_seen"] = con.wait(r"\bLOITER\b", 5.0) is not None
            # `mode NAME` on a PX4 vehicle: MAVProxy 1.8.75 with pymavlink 2.4.50 passes PX4's mode tuple
            # where a number belongs (its own bug: "required argument is not a float"); recorded, and
            # the mode set with DO_SET_MODE by MAVProxy's `long` command, as PX4 numbers it.
            t = con.send("mode POSCTL")
            out["mode_command"] = con.wait(r"AP: mode POSCTL", 3.0, t) is not None
            for mode, (main, sub) in (("POSCTL", (3, 0)), ("LOITER", (4, 3))):
                t = con.send(f"long DO_SET_MODE 1 {main} {sub}")
                out[f"mode_{mode}"] = con.wait(rf"AP: mode {mode}\b", 5.0, t) is not None
                out[f"prompt_{mode}"] = con.wait(rf"^{mode}> ", 5.0, t) is not None
            t = con.send("arm throttle")
            out["armed"] = con.wait(r"AP: armed", 5.0, t) is not None
            t = con.send("takeoff 2.5")
            out["takeoff"] = con.wait(r"TAKEOFF", 5.0, t) is not None
            out["takeoff_done"] = con.wait(r"AP: mode LOITER", 20.0, t + 0.5) is not None
            t = con.send(f"wp load {mission}")
            out["wp_loaded"] = con.wait(r"[Ss]ent all \d+ waypoints|Loaded \d+ waypoints|[Ss]ent waypoint", 10.0, t) \
                is not None
            time.sleep(1.0)
            t = con.send("long DO_SET_MODE 1 4 4")  # AUTO.MISSION
            out["mission_mode"] = con.wait(r"AP: mode MISSION", 5.0, t) is not None
            reached = []
            for seq in range(len(POINTS)):
                r = con.wait(rf"[Rr]eached (waypoint|wp) #?{seq}\b|Reached waypoint {seq}", 40.0, t)
                reached.append(r is not None)
            out["reached"] = reached
            con.send("long DO_SET_MODE 1 4 6")  # AUTO.LAND
            out["disarmed"] = con.wait(r"AP: disarmed", 40.0, t) is not None
            text = con.text()
            out["warnings"] = [line for line in text if re.search(r"[Ff]ence|[Bb]attery|FENCE|BATTERY", line)]
            out["tail"] = text[-15:]
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        print_result(lambda out: flight(out, Path(tmp)))


if __name__ == "__main__":
    main()
