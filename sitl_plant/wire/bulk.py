"""The plant's array path for a batch of ordinary wrench commands: what `VehicleEndpoint.datagram`
would do with each of them, done for the whole batch with a few attribute reads per command.

A period of a formation brings one THRUST_TORQUE_TARGET per vehicle, every one of them ordinary: for
the vehicle it was sent to, from its known ground station, stamped with the frame it answers, finite,
within the rotors' limits, for an armed vehicle already flying wrenches offboard. The per-endpoint
path handles each through eight calls (`datagram`, `_deliver`, `routed`, `handle_fast`, `_checked`,
`_on_fast_wrench`, `_lockstep_gate`, `command_wrench`) and one `FastCommand` object, about 9 us a
vehicle (`benchmarks/bench_commands.py`). Here a batch in which every command is ordinary is checked
first, whole, and then applied: the same counters, lockstep flags, rotor speeds and command times,
in the same order. A batch with anything else in it (another message, a new peer, a stale or
saturated command, a refused vehicle, an endpoint with a report or events due) is left untouched
for the per-endpoint path, which handles it, and reports what is wrong, exactly as before."""

from __future__ import annotations

from sitl_plant.autopilot.fleet import Fleet
from sitl_plant.autopilot.modes import FlightMode
from sitl_plant.autopilot.status import ControlSource
from sitl_plant.wire.commands import CommandBatch
from sitl_plant.wire.endpoint import VehicleEndpoint

Address = tuple[str, int]

_WRENCH, _OFFBOARD = ControlSource.WRENCH, FlightMode.OFFBOARD


def apply_ordinary(endpoints: list[VehicleEndpoint], fleet: Fleet, receivers: list[VehicleEndpoint],
                   addresses: list[Address], cmds: CommandBatch, lockstep: bool, now: float) -> bool:
    """Apply the batch `cmds` (datagram d received by receivers[d] from addresses[d]) if every command in
    it is ordinary, and return True; else change nothing and return False."""
    if not cmds.only_wrenches:
        return False
    for d, rcv in enumerate(receivers):
        if rcv.link.peer != addresses[d] or not rcv.poll_is_quiet():
            return False  # a new reply address (`datagram` learns it, may resend the frame), or work to do
    vehicles = cmds.vehicle.tolist()
    for v, stamp, target, d in zip(vehicles, cmds.time_usec.tolist(), cmds.target.tolist(), cmds.datagram.tolist(),
                                   strict=True):
        ep = endpoints[v]
        if ((target != 0 and target != ep.sysid) or (lockstep and stamp != ep.frame_us)
                or (ep is not receivers[d] and (ep.link.peer != addresses[d] or not ep.poll_is_quiet()))):
            return False  # the wrong target, a stale stamp; routed: a sender to learn, or work to do
        ap = ep.ap
        if ap.emergency or ap.source is not _WRENCH or ap.nav.mode is not _OFFBOARD:
            return False
    if not fleet.take_ordinary(cmds.vehicle, cmds.thrust, cmds.torque_flu, now):
        return False  # a wrench the autopilot would answer, or refuse: the per-endpoint path's
    # Every command was ordinary, and is held: what the per-endpoint path does with each, in arrival
    # order. The `finish_poll`s it would call have nothing to do (`poll_is_quiet`, checked above).
    for v in vehicles:
        ep = endpoints[v]
        ep.stats.rx_frames += 1
        if lockstep:
            ep.has_command = True
    return True
