"""Flying vehicles that close their own inner loop (issue 14): SET_ATTITUDE_TARGET from the paper's
outer loops, the OFFBOARD mode they need, its refusal and its loss.

PX4's offboard rules, which the SITL vehicle follows too: setpoints must stream before OFFBOARD (main
mode 6) is entered, a setpoint outside OFFBOARD is kept but not flown, and the vehicle leaves OFFBOARD
when its pilot (or anyone) selects another mode. So the station

- sends each vehicle's first setpoint and its MAV_CMD_DO_SET_MODE (custom, 6, 0) in one datagram, so
  that in lockstep both are read before the first control period is flown (the setpoint first: the
  vehicle sees it streaming), and asks again every OFFBOARD_RETRY_S until the COMMAND_ACK comes;
- takes a refusal (COMMAND_ACK other than ACCEPTED, or no answer within OFFBOARD_GIVE_UP_S) and a
  HEARTBEAT whose custom_mode is no longer OFFBOARD, after the ACK, as the end of that vehicle's
  flight by the station: `problems` names it, and `Station.fly` lands the others.

Thrust is normalised as PX4 and ArduPilot read it: MPC_THR_HOVER (read from the vehicle) of it
hovers the mass the station believes (the nominal one); the vehicle scales it by its own hover thrust
(`mavlink_dialect.frames.thrust_to_normalised`, the inverse of what the vehicle reads).
"""

from __future__ import annotations

import time

import numpy as np

from gcs_formation.control.setpoints import attitude_targets
from gcs_formation.scenario.model import Scenario
from gcs_formation.station.links import GCS_COMPID, GCS_SYSID, VehicleLink
from mavlink_dialect import fastcodec as fc
from mavlink_dialect import mavlink
from mavlink_dialect.frames import body_rates_flu_to_frd, euler_enu_to_ned, euler_to_quaternion, thrust_to_normalised
from mavlink_dialect.kernels import pack_kernel
from mavlink_dialect.px4_modes import MAIN_OFFBOARD, decode_custom_mode, mode_name

OFFBOARD_RETRY_S = 1.0
"""An unanswered OFFBOARD request is sent again this often (wall)."""

OFFBOARD_GIVE_UP_S = 5.0
"""No answer to the OFFBOARD request within this long (wall): the vehicle is taken to refuse it."""

HOVER_PARAM = "MPC_THR_HOVER"

SAT = fc.MessageLayout.of(mavlink.MAVLink_set_attitude_target_message)
IDENTITY = (1.0, 0.0, 0.0, 0.0)
_SAT_META = np.array([[SAT.dtype.itemsize, SAT.msgid, SAT.crc_extra]], np.int64)

_RATES_IGNORED = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                  | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                  | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)

STREAMING, REQUESTED, OFFBOARD, RELEASED = "streaming", "requested", "offboard", "released"


class OffboardControl:
    """The attitude-level commands and the OFFBOARD state of every vehicle the station flies."""

    def __init__(self, scenario: Scenario, links: list[VehicleLink]) -> None:
        self.command = scenario.command
        self.links = links
        self.believed_hover_n = [v.nominal_params.hover_thrust_n for v in scenario.vehicles]
        self.state = {lk.sysid: STREAMING for lk in links if not lk.remote}
        self._asked: dict[int, tuple[float, float]] = {}
        """sysid -> (first request, latest request), wall (monotonic)."""

    def hover_norm(self, lk: VehicleLink) -> float:
        return float(lk.params[HOVER_PARAM])

    def send(self, io: object, idx: list[int], stamps_us: list[int], out: np.ndarray, meas: np.ndarray,
             stop: set[int]) -> None:
        """SET_ATTITUDE_TARGET to links[idx[j]] stamped stamps_us[j] (time_boot_ms: the frame's ms), from
        the controller's rows `out`; rows in `stop` (touched down) get zero thrust, level. Packed for all
        unsigned links at once (`fastcodec`; a signed link packs its own). A vehicle not yet asked gets
        its OFFBOARD request in the same datagram."""
        links = [self.links[i] for i in idx]
        n = len(idx)
        tg = attitude_targets(out[idx], meas[idx], self.command)
        rec = SAT.records(n)
        rec["time_boot_ms"] = np.asarray(stamps_us, dtype=np.int64) // 1000
        rec["target_system"] = [lk.sysid for lk in links]
        rec["target_component"] = 1
        down = np.array([i in stop for i in idx], dtype=bool)
        if tg.euler_enu is None:
            rec["q"] = IDENTITY
            rec["type_mask"] = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
            rates = body_rates_flu_to_frd(tg.rates_flu)
            rec["body_roll_rate"], rec["body_pitch_rate"], rec["body_yaw_rate"] = rates.T
        else:
            rec["q"] = euler_to_quaternion(*euler_enu_to_ned(tg.euler_enu).T)
            rec["type_mask"] = _RATES_IGNORED
        rec["thrust"] = thrust_to_normalised(np.where(down, 0.0, tg.thrust_n), [self.hover_norm(lk) for lk in links],
                                             [self.believed_hover_n[i] for i in idx])
        rec["q"][down] = IDENTITY
        rec["type_mask"][down] = _RATES_IGNORED
        datas = [b""] * n
        fast = [j for j, lk in enumerate(links) if lk.signing is None]
        if fast:
            seq = np.array([links[j].mav.seq for j in fast], dtype=np.uint8)
            m = len(fast)
            # The codec's kernel itself (`fastcodec.pack_frames` without its checks: the records are ours).
            packed, off = pack_kernel(rec[fast].view(np.uint8), _SAT_META, seq, np.full(m, GCS_SYSID, np.uint8),
                                      np.full(m, GCS_COMPID, np.uint8))
            buf = packed.tobytes()
            for k, j in enumerate(fast):
                links[j].mav.seq = int(seq[k])
                datas[j] = buf[off[k]:off[k + 1]]
        for j, lk in enumerate(links):
            if lk.signing is not None:
                r = rec[j]
                datas[j] = lk.pack(mavlink.MAVLink_set_attitude_target_message(
                    int(r["time_boot_ms"]), lk.sysid, 1, int(r["type_mask"]), [float(v) for v in r["q"]],
                    float(r["body_roll_rate"]), float(r["body_pitch_rate"]), float(r["body_yaw_rate"]),
                    float(r["thrust"])))
            datas[j] += self._mode_request(lk)
        io.send_packed(idx, datas)  # type: ignore[attr-defined]

    def _mode_request(self, lk: VehicleLink) -> bytes:
        """DO_SET_MODE OFFBOARD, packed, when this vehicle is still to be asked or asked again; else b""."""
        now = time.monotonic()
        state = self.state.get(lk.sysid)
        first, last = self._asked.get(lk.sysid, (now, -1e9))
        if not (state == STREAMING or (state == REQUESTED and now - last > OFFBOARD_RETRY_S)):
            return b""
        self.state[lk.sysid] = REQUESTED
        self._asked[lk.sysid] = (first, now)
        return lk.pack(mavlink.MAVLink_command_long_message(
            lk.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(MAIN_OFFBOARD), 0.0, 0.0, 0.0, 0.0, 0.0))

    def problems(self) -> list[tuple[int, str]]:
        """(sysid, what) for each vehicle that refused OFFBOARD (with its latest warning, the reason a
        PX4 gives in a STATUSTEXT: call this before the texts are taken) or left it since the last call;
        each is released (named once, then left alone)."""
        now = time.monotonic()
        found = []
        for lk in self.links:
            state = self.state.get(lk.sysid)
            events, lk.mode_events[:] = list(lk.mode_events), []
            if state in (None, RELEASED):
                continue
            why = None
            for kind, value in events:
                if kind == "ack" and state == REQUESTED:
                    if value == mavlink.MAV_RESULT_ACCEPTED:
                        state = OFFBOARD
                    else:
                        entry = mavlink.enums["MAV_RESULT"].get(value)
                        said = [text for severity, text in lk.statustext if severity <= mavlink.MAV_SEVERITY_WARNING]
                        why = (f"refused OFFBOARD ({entry.name if entry is not None else value}"
                               f"{': ' + said[-1] if said else ''})")
                        break
                elif kind == "mode" and state == OFFBOARD and decode_custom_mode(value)[0] != MAIN_OFFBOARD:
                    why = f"left OFFBOARD (now {mode_name(value)})"
                    break
            if why is None and state == REQUESTED and now - self._asked[lk.sysid][0] > OFFBOARD_GIVE_UP_S:
                why = f"no answer to the OFFBOARD request within {OFFBOARD_GIVE_UP_S:g} s"
            self.state[lk.sysid] = RELEASED if why is not None else state
            if why is not None:
                found.append((lk.sysid, why))
        return found
