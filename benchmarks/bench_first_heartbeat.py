"""Issue 16: a fresh install's first `sitl-plant`, to its first HEARTBEAT and to its vehicle being up.

    python benchmarks/bench_first_heartbeat.py [--json]

Starts `sitl-plant --listen 127.0.0.1:PORT` with an empty numba cache (`NUMBA_CACHE_DIR` set to a
new directory: what a fresh install or an upgrade has), then again with that cache filled (every
later start). A ground-station socket sends a HEARTBEAT to the vehicle every 0.2 s from the
process's start and notes when the first HEARTBEAT comes back (MAV_STATE_BOOT while the kernels
compile) and when the first with MAV_STATE_STANDBY does (the vehicle is up). Also whether the
plant said on stderr, once, that it was compiling. The project's own cache is not touched.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_dialect import mavlink  # noqa: E402
from tests.sitl_helpers import free_udp_ports  # noqa: E402

TIMEOUT_S = 120.0


def start_once(cache_dir: Path) -> dict:
    port = free_udp_ports(1)[0]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.01)
    mav = mavlink.MAVLink(None, 255, 190)
    hello = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--listen", f"127.0.0.1:{port}"], cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first = up = None
    try:
        next_hello = t0
        while up is None and time.monotonic() < t0 + TIMEOUT_S and proc.poll() is None:
            now = time.monotonic()
            if now >= next_hello:
                gcs.sendto(hello, ("127.0.0.1", port))
                next_hello = now + 0.2
            try:
                data = gcs.recv(65535)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() != "HEARTBEAT":
                    continue
                t = time.monotonic() - t0
                first = t if first is None else first
                if m.system_status == mavlink.MAV_STATE_STANDBY:
                    up = t
    finally:
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate(timeout=10)
        gcs.close()
    return {"first_heartbeat_s": first, "vehicle_up_s": up,
            "said_compiling": err.count("compiling the numba kernels")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "numba"
        fresh = start_once(cache)
        cached = start_once(cache)
    result = {"fresh_install": fresh, "cached": cached}
    if args.json:
        print(json.dumps(result))
        return
    for name, r in result.items():
        print(f"{name:14s} first HEARTBEAT {r['first_heartbeat_s']:.2f} s, vehicle up (STANDBY) "
              f"{r['vehicle_up_s']:.2f} s, said it was compiling: {r['said_compiling']}")


if __name__ == "__main__":
    main()
