"""One bus process for tests/test_bus_close.py: rounds of a Zenoh session made as Skein's
processes make theirs (`zenoh_config`, `open_session`), with a subscriber, a publisher that keeps
putting and a liveliness token. SIGUSR1 ends a round, at the same moment as in its peers: the
process undeclares them and closes the session on its main thread, with no backstop, prints how
long the close took, and opens the next. SIGTERM (or --rounds done) ends the process.

    python -m tests.bus_close_child --listen tcp/127.0.0.1:P | --connect tcp/127.0.0.1:P [...] --rounds N
"""

from __future__ import annotations

import argparse
import signal
import time

from sitl_plant.bus.session import open_session, zenoh_config


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--name", default="peer")
    p.add_argument("--rounds", type=int, default=1)
    a = p.parse_args()
    stop: list[int] = []
    signal.signal(signal.SIGUSR1, lambda *_: stop.append(signal.SIGUSR1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(signal.SIGTERM))
    for _ in range(a.rounds):
        session = open_session(zenoh_config(listen=a.listen, connect=a.connect))
        sub = session.declare_subscriber("skein/test/**", lambda s: None)
        pub = session.declare_publisher(f"skein/test/{a.name}")
        token = session.liveliness().declare_token(f"skein/test/alive/{a.name}")
        print("ready", flush=True)
        while not stop:
            pub.put(b"x")
            time.sleep(0.005)
        t = time.monotonic()
        token.undeclare()
        pub.undeclare()
        sub.undeclare()
        session.close()
        print(f"closed {time.monotonic() - t:.3f}", flush=True)
        if stop.pop() == signal.SIGTERM:
            return


if __name__ == "__main__":
    main()
