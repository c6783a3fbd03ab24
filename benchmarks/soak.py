"""Soak (issue 18): 1 + 20 vehicles in real time for 10 minutes, an operator busy all along.

    python benchmarks/soak.py [--minutes 10] [--rt-priority N] [--json]

One `gcs-formation run --scenario swarm21 --realtime` (the 21 vehicles in one plant process, with
the wind service and the station: every part its own process, on loopback) flies for the given
minutes. Every minute (a third of a shorter run) an operator sends `hold`, then `resume` 10 s
later, then a new formation (follower 2 moved by 0.3 m, and back the next minute) over the bus:
an operator script with one Zenoh session (`Operator`), making the calls the command line makes.
At the end it reports:

- the resident memory of each process (plant, wind service, station, its log writer) one minute in and at the end,
  and its growth (target: under 20 MB);
- the share of control periods met and the p99 latency (the station's own count; target 99.5 %);
- the operator commands sent and answered (none may be lost);
- the log's completeness: every control period recorded, each operator command in its events.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs_formation.bus.payloads import load_offsets  # noqa: E402
from gcs_formation.log.schemas import TOPIC_EVENTS, TOPIC_STEP  # noqa: E402
from gcs_formation.run.ports import free_port  # noqa: E402
from gcs_formation.scenario.parse import load_scenario  # noqa: E402


def descendants(pid: int) -> list[int]:
    """Every process below pid (Linux /proc)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(c) for t in os.listdir(f"/proc/{p}/task")
                    for c in Path(f"/proc/{p}/task/{t}/children").read_text().split()]
        except OSError:
            continue
        out += kids
        todo += kids
    return out


def rss_by_role(run_pid: int) -> dict[str, float]:
    """Resident memory (MB) of the run's children, by role (from their command lines)."""
    roles: dict[str, float] = {}
    for pid in descendants(run_pid):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            rss_kb = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                          if line.startswith("VmRSS:"))
        except (OSError, StopIteration):
            continue
        words = [w.decode(errors="replace") for w in cmd]
        role = ("plant" if "sitl_plant.cli" in words else "wind service" if "wind" in words
                else "station" if "fly" in words else "log writer" if "gcs_formation.log.offload" in words else None)
        if role is not None:
            roles[role] = roles.get(role, 0.0) + rss_kb / 1024.0
    return roles


def log_counts(path: Path) -> tuple[int, int]:
    """(control periods recorded, operator commands logged as done), streamed through the file: a
    long swarm log does not fit `read_log`'s in-memory record comfortably."""
    from mcap.reader import make_reader

    periods = ops = 0
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[TOPIC_STEP, TOPIC_EVENTS]):
            if channel.topic == TOPIC_STEP:
                periods += 1
            else:
                text = json.loads(message.data).get("message", "")
                ops += text.startswith("operator: ") and ": ok" in text
    return periods, ops


class Operator:
    """An operator script: one Zenoh session to the station, kept for the whole soak, sending what
    `gcs-formation hold|resume|formation set` send (the same `bus.operator` calls). One process, not
    one per command: a command-line start costs a core for a second, which is the harness's load,
    not the system's."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        from sitl_plant.bus.session import open_session, zenoh_config

        self.run_id = run_id
        self.session = open_session(zenoh_config(connect=[endpoint]))
        self.refused: list[str] = []

    def send(self, command: str, update: object = None) -> bool:
        """One command; False (and its reason in `refused`) unless the station accepted it."""
        from gcs_formation.bus.operator import send_command
        from sitl_plant.bus.envelope import BusTimeoutError

        try:
            reply = send_command(self.run_id, command, update, timeout_s=10.0, session=self.session)
        except BusTimeoutError as exc:
            self.refused.append(f"{command}: no answer: {exc}")
            return False
        if not reply.ok:
            self.refused.append(f"{command}: refused: {reply.reason}")
        return reply.ok

    def close(self) -> None:
        self.session.close()


def soak(minutes: float, rt_priority: int | None = None) -> dict[str, object]:
    scenario = load_scenario("swarm21")
    base = {v.sysid: v.offsets.sample(0.0)[0] for v in scenario.vehicles if v.offsets is not None}
    mover = sorted(base)[0]
    duration = minutes * 60.0
    port = free_port()
    run_id = f"soak{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "soak.mcap"
        offsets = Path(tmp) / "offsets.toml"
        run = subprocess.Popen([sys.executable, "-m", "gcs_formation.cli", "run", "--scenario", "swarm21",
                                "--realtime", "--duration", repr(duration), "--vehicles-per-plant", "21",
                                "--json", "--log", str(log), "--zenoh-listen", f"tcp/127.0.0.1:{port}",
                                "--run-id", run_id, "--timeout", repr(1.5 * duration + 180.0),
                                *(["--rt-priority", str(rt_priority)] if rt_priority is not None else [])],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sent = answered = 0
        mem_start: dict[str, float] = {}
        mem_end: dict[str, float] = {}
        op = Operator(f"tcp/127.0.0.1:{port}", run_id)
        try:
            t0 = time.monotonic()
            minute = 0
            every = 60.0 if minutes >= 3 else duration / 3  # a shorter --minutes: three rounds
            while run.poll() is None:
                t = time.monotonic() - t0
                if t > every * (minute + 1) and t < duration - 15.0:
                    minute += 1
                    if not mem_start:
                        mem_start = rss_by_role(run.pid)
                    answered += op.send("hold")
                    time.sleep(10.0)
                    answered += op.send("resume")
                    shift = 0.3 if minute % 2 else 0.0
                    o = [float(x) for x in base[mover]]
                    offsets.write_text(f"[[followers]]\nsysid = {mover}\n"
                                       f"offset_m = [{o[0] + shift!r}, {o[1]!r}, {o[2]!r}]\n")
                    update = load_offsets(offsets)
                    answered += op.send(update.KIND, update)
                    sent += 3
                if t > duration - 5.0 and not mem_end:
                    mem_end = rss_by_role(run.pid)
                time.sleep(0.5)
            out, err = run.communicate(timeout=60)
        finally:
            op.close()
            if run.poll() is None:
                run.send_signal(signal.SIGINT)
                try:
                    run.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    run.kill()
                    run.communicate(timeout=10)
        if run.returncode != 0:
            raise SystemExit(f"soak: the run failed ({run.returncode}): {err[-2000:]}")
        summary = json.loads(out)
        print(f"soak: the run's summary: {json.dumps(summary['realtime'])}", file=sys.stderr, flush=True)
        recorded, ops_logged = log_counts(log)
        periods = round(summary["sim_time_s"] / scenario.control_period_s)
    rt = summary["realtime"]
    return {
        "minutes": minutes, "vehicles": len(scenario.vehicles), "rt_priority": rt_priority,
        "memory_mb": {role: {"after_1_min": round(mem_start.get(role, float("nan")), 1),
                             "end": round(mem_end.get(role, float("nan")), 1),
                             "growth": round(mem_end.get(role, float("nan")) - mem_start.get(role, float("nan")), 1)}
                      for role in sorted(set(mem_start) | set(mem_end))},
        "periods": rt["periods"], "deadlines_met": rt["deadlines_met"], "p99_latency_ms": rt["p99_latency_ms"],
        "operator_commands": {"sent": sent, "answered": answered, "in_log": ops_logged, "refused": op.refused},
        "log": {"periods_recorded": recorded, "periods_flown": periods, "complete": abs(recorded - periods) <= 1},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="the run's --rt-priority (the plant's control loop at N, the station's at N + 1)")
    p.add_argument("--json", action="store_true", help="one JSON object")
    a = p.parse_args()
    if not 0.5 <= a.minutes <= 240:
        p.error("--minutes must be within [0.5, 240]")
    r = soak(a.minutes, a.rt_priority)
    if a.json:
        print(json.dumps(r))
        return
    print(f"soak: {r['minutes']:g} min, {r['vehicles']} vehicles in real time")
    for role, m in r["memory_mb"].items():
        print(f"  {role:13s} {m['after_1_min']:7.1f} MB after 1 min, {m['end']:7.1f} MB at the end "
              f"(growth {m['growth']:+.1f} MB)")
    print(f"  periods met  {100 * r['deadlines_met']:.2f} % of {r['periods']}, "
          f"p99 latency {r['p99_latency_ms']:.2f} ms")
    o = r["operator_commands"]
    print(f"  operator     {o['answered']} of {o['sent']} commands answered, {o['in_log']} in the log's events")
    for line in o["refused"]:
        print(f"               {line}")
    lg = r["log"]
    print(f"  log          {lg['periods_recorded']} of {lg['periods_flown']} periods recorded "
          f"({'complete' if lg['complete'] else 'INCOMPLETE'})")


if __name__ == "__main__":
    main()
