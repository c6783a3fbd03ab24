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

from gcs_formation.control.outputs import N_OUT
from gcs_formation.control.setpoints import RATES, target_rows
from gcs_formation.scenario.model import Scenario
from gcs_formation.station.links import GCS_COMPID, GCS_SYSID, VehicleLink
from mavlink_dialect import fastcodec as fc
from mavlink_dialect import mavlink
from mavlink_dialect.compiled import kernel
from mavlink_dialect.frames import (
    BODY_FLU_FRD,
    EULER_ENU_NED,
    column_map,
    convert_component,
    euler_to_quaternion,
    thrust_to_normalised,
)
from mavlink_dialect.kernels import pack_kernel, put_bytes, put_uint
from mavlink_dialect.px4_modes import MAIN_OFFBOARD, decode_custom_mode, mode_name

OFFBOARD_RETRY_S = 1.0
"""An unanswered OFFBOARD request is sent again this often (wall)."""

OFFBOARD_GIVE_UP_S = 5.0
"""No answer to the OFFBOARD request within this long (wall): the vehicle is taken to refuse it."""

HOVER_PARAM = "MPC_THR_HOVER"

SAT = fc.MessageLayout.of(mavlink.MAVLink_set_attitude_target_message)
SAT_SIZE = SAT.dtype.itemsize
_SAT_META = np.array([[SAT.dtype.itemsize, SAT.msgid, SAT.crc_extra]], np.int64)

RATES_IGNORED = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE

STREAMING, REQUESTED, OFFBOARD, RELEASED = "streaming", "requested", "offboard", "released"

_EULER_NED = np.array(column_map(EULER_ENU_NED, 0, euler=True), np.float64)
_RATES_FRD = np.array(column_map(BODY_FLU_FRD, 0), np.float64)
_SAT_OFF = np.array([SAT.dtype.fields[f][1] for f in ("time_boot_ms", "q", "body_roll_rate", "thrust", "target_system",
                                                       "target_component", "type_mask")], np.int64)
"""Byte offsets in the payload; q and the three rates are contiguous float32s."""

if (SAT.dtype.fields["q"][0] != np.dtype(("<f4", (4,))) or SAT.dtype.fields["body_yaw_rate"][1] != _SAT_OFF[2] + 8
        or SAT.dtype.fields["time_boot_ms"][0] != np.dtype("<u4")):
    raise TypeError("SET_ATTITUDE_TARGET: expected uint32 time_boot_ms, float q[4], float body rates")


@kernel
def _payloads(euler: np.ndarray, rates_flu: np.ndarray, thrust: np.ndarray, use_att: bool, down: np.ndarray,
              hover_norm: np.ndarray, believed_n: np.ndarray, stamps_us: np.ndarray, target: np.ndarray,
              euler_ned: np.ndarray, rates_frd: np.ndarray, off: np.ndarray) -> np.ndarray:
    """SET_ATTITUDE_TARGET payloads (one record per row, the wire's frames and units): the attitude as the
    NED/FRD quaternion (rates ignored) or the FRD body rates (attitude ignored), the thrust normalised;
    a row `down` is level with no thrust. The conversions are `mavlink_dialect.frames`' own."""
    n = euler.shape[0]
    size = SAT_SIZE
    payloads = np.zeros(n * size, np.uint8)
    f = np.empty(8, np.float32)  # q (4), body rates (3), thrust
    fb = f.view(np.uint8)
    for i in range(n):
        base = i * size
        f[:] = 0.0
        f[0] = 1.0
        mask = RATES_IGNORED
        if not down[i]:
            if use_att:
                e = np.empty(3)
                for k in range(3):
                    e[k] = convert_component(euler[i, int(euler_ned[k, 0])], euler_ned[k, 1], euler_ned[k, 2] != 0.0)
                q = euler_to_quaternion(e[0], e[1], e[2])
                f[0], f[1], f[2], f[3] = q[0], q[1], q[2], q[3]
            else:
                mask = ATTITUDE_IGNORE
                for k in range(3):
                    f[4 + k] = convert_component(rates_flu[i, int(rates_frd[k, 0])], rates_frd[k, 1], False)
            f[7] = thrust_to_normalised(thrust[i], hover_norm[i], believed_n[i])
        put_uint(payloads, base + off[0], np.uint64(stamps_us[i] // 1000), 4)
        put_bytes(payloads, base + off[1], fb, 0, 28)  # q, then the three body rates
        put_bytes(payloads, base + off[3], fb, 28, 4)
        payloads[base + off[4]] = target[i]
        payloads[base + off[5]] = 1
        payloads[base + off[6]] = mask
    return payloads


class OffboardControl:
    """The attitude-level commands and the OFFBOARD state of every vehicle the station flies."""

    def __init__(self, scenario: Scenario, links: list[VehicleLink]) -> None:
        self.command = scenario.command
        self.links = links
        self.believed_hover_n = [v.nominal_params.hover_thrust_n for v in scenario.vehicles]
        self.state = {lk.sysid: STREAMING for lk in links if not lk.remote}
        self._asked: dict[int, tuple[float, float]] = {}
        """sysid -> (first request, latest request), wall (monotonic)."""
        # Loaded (the first time: compiled) now, not in the first control period of a real-time flight.
        z3, one = np.zeros((1, 3)), np.ones(1)
        for rates in (False, True):
            target_rows(np.zeros((1, N_OUT)), np.zeros((1, 12)), rates)
            _payloads(z3, z3, one, not rates, np.zeros(1, np.bool_), one, one, np.zeros(1, np.int64),
                      np.ones(1, np.uint8), _EULER_NED, _RATES_FRD, _SAT_OFF)

    def hover_norm(self, lk: VehicleLink) -> float:
        return float(lk.params[HOVER_PARAM])

    def send(self, io: object, idx: list[int], stamps_us: list[int], out: np.ndarray, meas: np.ndarray,
             stop: set[int]) -> None:
        """SET_ATTITUDE_TARGET to links[idx[j]] stamped stamps_us[j] (time_boot_ms: the frame's ms), from
        the controller's rows `out`; rows in `stop` (touched down) get zero thrust, level. Packed for all
        unsigned links at once (`_payloads`, then the codec's kernel; a signed link packs its own). A
        vehicle not yet asked gets its OFFBOARD request in the same datagram."""
        links = [self.links[i] for i in idx]
        n = len(idx)
        rates = self.command == RATES
        euler, rates_flu, thrust = target_rows(np.ascontiguousarray(out[idx]), np.ascontiguousarray(meas[idx]), rates)
        payloads = _payloads(euler, rates_flu, thrust, not rates, np.array([i in stop for i in idx], np.bool_),
                             np.array([self.hover_norm(lk) for lk in links]),
                             np.array([self.believed_hover_n[i] for i in idx]), np.asarray(stamps_us, np.int64),
                             np.array([lk.sysid for lk in links], np.uint8), _EULER_NED, _RATES_FRD, _SAT_OFF)
        rec = payloads.view(SAT.dtype)
        datas = [b""] * n
        fast = [j for j, lk in enumerate(links) if lk.signing is None]
        if fast:
            seq = np.array([links[j].mav.seq for j in fast], dtype=np.uint8)
            m = len(fast)
            # The codec's kernel itself (`fastcodec.pack_frames` without its checks: the records are ours).
            packed, off = pack_kernel(payloads if m == n else rec[fast].view(np.uint8), _SAT_META, seq,
                                      np.full(m, GCS_SYSID, np.uint8), np.full(m, GCS_COMPID, np.uint8))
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
