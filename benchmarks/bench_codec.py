"""MAVLink codec throughput (messages/s): `mavlink_dialect.fastcodec` against pymavlink, per batch of N vehicles.

Two message sets, the hot paths of a formation run:

- ATT+LPN+GT: what a vehicle sends each period (ATTITUDE, LOCAL_POSITION_NED, SKEIN_GROUND_TRUTH), one
  datagram of three frames per vehicle;
- TTT: what the ground station sends each period (THRUST_TORQUE_TARGET), one frame per vehicle.

pack: pymavlink is ``msg.pack(mav)`` of message objects built beforehand (their construction not
timed), seq/sysid set per vehicle; fast is one `pack_frames` call from filled records (filling not timed).
parse: pymavlink is ``mav.parse_buffer(datagram)`` per datagram (field values then on message objects);
fast is one `scan` of all N datagrams (bounds given) plus one `extract` per message type (values in
structured arrays). Payloads are random (about a third of the frames truncated). Numba's kernels are
loaded in a warm-up that is not timed; each figure is the best of several repeats.

    python benchmarks/bench_codec.py [--json] [--repeats R] [--vehicles 1 21 101]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavlink_dialect import fastcodec as fc
from mavlink_dialect import mavlink

SETS: dict[str, list[type]] = {
    "ATT+LPN+GT": [mavlink.MAVLink_attitude_message, mavlink.MAVLink_local_position_ned_message,
                   mavlink.MAVLink_skein_ground_truth_message],
    "TTT": [mavlink.MAVLink_thrust_torque_target_message],
}


def _best_per_call(fn: Callable[[], object], repeats: int, min_s: float = 0.05) -> float:
    """Seconds per call: best over repeats of a loop long enough to time (>= min_s)."""
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    loops = max(1, math.ceil(min_s / once))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn()
        best = min(best, (time.perf_counter() - t0) / loops)
    return best


def _records(layout: fc.MessageLayout, n: int, rng: np.random.Generator) -> np.ndarray:
    rec = layout.records(n)
    for name in layout.dtype.names:
        sub = layout.dtype[name]
        shape = (n, *sub.shape)
        if sub.base.kind == "f":
            rec[name] = rng.standard_normal(shape)
        else:
            rec[name] = rng.integers(0, np.iinfo(sub.base).max, shape, dtype=np.uint64, endpoint=True) \
                .astype(sub.base)
    raw = rec.view(np.uint8).reshape(n, layout.dtype.itemsize)
    for i in range(0, n, 3):  # a zero tail: truncated on the wire
        raw[i, layout.dtype.itemsize // 2:] = 0
    return rec


def _message(cls: type, rec: np.void) -> mavlink.MAVLink_message:
    return cls(*(rec[name].tolist() for name in cls.fieldnames))


def bench(set_name: str, n: int, repeats: int) -> list[dict[str, object]]:
    classes = SETS[set_name]
    rng = np.random.default_rng(n)
    layouts = [fc.MessageLayout.of(c) for c in classes]
    recs = [_records(lay, n, rng) for lay in layouts]
    parts = list(zip(layouts, recs, strict=True))
    seq = np.zeros(n, np.uint8)
    sysid = np.arange(1, n + 1, dtype=np.uint8)
    msgs = [[_message(c, r[i]) for c, r in zip(classes, recs, strict=True)] for i in range(n)]
    mavs = [mavlink.MAVLink(None, int(sysid[i]), 1) for i in range(n)]
    known = fc.KnownMessages.of()
    n_msgs = n * len(classes)

    def py_pack() -> list[bytes]:
        out = []
        for mav, ms in zip(mavs, msgs, strict=True):
            frames = []
            for m in ms:
                frames.append(m.pack(mav))
                mav.seq = (mav.seq + 1) % 256
            out.append(b"".join(frames))
        return out

    def fast_pack() -> tuple[bytes, np.ndarray]:
        return fc.pack_frames(parts, seq, sysid, 1)

    buf, offsets = fast_pack()
    grams = [buf[offsets[i]:offsets[i + 1]] for i in range(n)]
    parser = mavlink.MAVLink(None)

    def py_parse() -> int:
        count = 0
        for g in grams:
            count += len(parser.parse_buffer(g) or ())
        return count

    def fast_parse() -> int:
        index = fc.scan(buf, known, offsets)
        return sum(len(fc.extract(buf, index, index.rows(lay.msgid), lay)) for lay in layouts)

    if py_parse() != n_msgs or fast_parse() != n_msgs:
        raise RuntimeError("a parser lost frames")
    rows = []
    for op, py, fast in (("pack", py_pack, fast_pack), ("parse", py_parse, fast_parse)):
        t_py = _best_per_call(py, repeats)
        t_fast = _best_per_call(fast, repeats)
        rows.append({"messages": set_name, "vehicles": n, "op": op, "pymavlink_msgs_per_s": n_msgs / t_py,
                     "fast_msgs_per_s": n_msgs / t_fast, "speedup": t_py / t_fast,
                     "pymavlink_us_per_msg": 1e6 * t_py / n_msgs, "fast_us_per_msg": 1e6 * t_fast / n_msgs})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--repeats", type=int, default=5, help="repeats, best kept (default 5)")
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 21, 101], help="vehicles per batch")
    args = ap.parse_args(argv)
    fc.warm_up()
    rows = [r for s in SETS for n in args.vehicles for r in bench(s, n, args.repeats)]
    if args.json:
        print(json.dumps({"unit": "messages per second", "rows": rows, "python": platform.python_version(),
                          "machine": platform.machine()}, indent=2))
        return 0
    print(f"MAVLink 2 codec, messages/s (best of {args.repeats}); fast = mavlink_dialect.fastcodec")
    print(f"{'messages':<11} {'N':>4} {'op':<6} {'pymavlink':>11} {'fast':>12} {'speed-up':>9} "
          f"{'us/msg py':>10} {'us/msg fast':>12}")
    for r in rows:
        print(f"{r['messages']:<11} {r['vehicles']:>4} {r['op']:<6} {r['pymavlink_msgs_per_s']:>11,.0f} "
              f"{r['fast_msgs_per_s']:>12,.0f} {r['speedup']:>8.1f}x {r['pymavlink_us_per_msg']:>10.2f} "
              f"{r['fast_us_per_msg']:>12.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
