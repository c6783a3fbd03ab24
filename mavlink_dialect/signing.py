"""MAVLink 2 message signing for Skein: key files, per-link signing state, replay policy.

Shared by the plant (`sitl_plant/link.py`) and the ground station. The wire format and the rules are
the MAVLink signing spec (https://mavlink.io/en/guide/message_signing.html):

- a signed frame has incompatibility flag 0x01 and 13 more bytes: link id (1), timestamp (6, little
  endian, 10 us units since 2015-01-01 00:00 UTC), signature (6) = the first 48 bits of
  SHA-256(secret key + header + payload + CRC + link id + timestamp);
- a sender's timestamps increase by at least 1 per frame; its clock starts at the wall clock;
- a receiver keeps the last accepted timestamp of every stream (link id, system id, component id) and
  refuses a frame whose timestamp is not newer (a replay). A stream it has not seen yet must not be
  more than one minute behind the receiver's own timestamp (`NEW_STREAM_WINDOW`);
- an accepted timestamp newer than the receiver's own moves the receiver's clock forward.

Unlike pymavlink's `MAVLink.check_signature`, `LinkSigning.verify` checks the signature *before* it
looks at or stores the timestamp, as the C library does: a frame forged without the key cannot move a
stream's timestamp (pymavlink's order lets one such frame with a huge timestamp lock the real sender
out) and cannot grow the stream table.

Key files hold the 32-byte key as 64 hex characters (whitespace ignored). Make one with

    python -m mavlink_dialect.signing keygen PATH      # mode 0600, never overwrites
    python -m mavlink_dialect.signing check PATH       # validate; prints the key id, not the key

Nothing here prints, logs or puts the key in a message or repr: `key_id` (a hash) names a key.

Station side, on a pymavlink connection speaking the Skein dialect::

    sysid, key = parse_key_spec("2=keys/v2.key")   # or load_key(path); KeyFileError: one line
    signing = LinkSigning(key)                    # one per vehicle link
    signing.attach(conn.mav)          # signs what conn.mav packs; refuses unsigned/forged/replayed frames
    signing.counters                  # accepted, unsigned, bad_signature, replayed
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import os
import secrets
import stat
import string
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any, NoReturn

KEY_BYTES = 32
KEY_HEX_CHARS = 2 * KEY_BYTES
MAVLINK_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC, the origin of signing timestamps."""
TICKS_PER_S = 100_000
"""Signing timestamps count 10 us ticks."""
NEW_STREAM_WINDOW = 60 * TICKS_PER_S
"""A stream seen for the first time may be at most this far behind the receiver's timestamp (1 min)."""
SIGNATURE_BLOCK_LEN = 13
IFLAG_SIGNED = 0x01
_MIN_SIGNED_FRAME = 10 + 2 + SIGNATURE_BLOCK_LEN  # header, (empty payload), CRC, signature block
_MAX_KEY_FILE_BYTES = 4096
_HEX = frozenset(string.hexdigits)
_TAIL = struct.Struct("<BQ")  # link id + 64-bit timestamp, of which 48 bits go on the wire


class KeyFileError(ValueError):
    """A key file that cannot be used; the message is one line and never contains key material."""


def parse_key(text: str, source: str) -> bytes:
    """The key in `text` (64 hex characters, any whitespace ignored); `source` names it in errors."""
    digits = "".join(text.split())
    if len(digits) != KEY_HEX_CHARS:
        raise KeyFileError(f"{source}: expected a {KEY_BYTES}-byte key as {KEY_HEX_CHARS} hex characters, "
                           f"found {len(digits)} characters")
    if not _HEX.issuperset(digits):
        raise KeyFileError(f"{source}: expected {KEY_HEX_CHARS} hex characters (0-9, a-f), found other characters")
    key = bytes.fromhex(digits)
    if not any(key):
        # SETUP_SIGNING uses an all-zero key to mean "signing off": never accept it as a key.
        raise KeyFileError(f"{source}: an all-zero key is not a key")
    return key


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read and validate a key file. Raises `KeyFileError` (one line, naming the file)."""
    try:
        with open(path, "rb") as f:
            data = f.read(_MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror or exc}") from None
    if len(data) > _MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{path}: too large for a key file ({KEY_HEX_CHARS} hex characters expected)")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: expected {KEY_HEX_CHARS} hex characters, found binary data") from None
    return parse_key(text, str(path))


def parse_key_spec(spec: str, option: str = "--signing-key-file") -> tuple[int, bytes]:
    """`SYSID=PATH` (a ground station's per-vehicle key option) -> (system id, key). Raises
    `KeyFileError` naming `option`."""
    sysid, sep, path = spec.partition("=")
    sysid = sysid.strip()
    if not sep or not path or not sysid.isdigit() or not 1 <= int(sysid) <= 255:
        raise KeyFileError(f"{option}: expected SYSID=PATH with a system id in 1..255, got {spec!r}")
    try:
        return int(sysid), load_key(path)
    except KeyFileError as exc:
        raise KeyFileError(f"{option}: {exc}") from None


def key_file_warning(path: str | os.PathLike[str]) -> str | None:
    """A one-line warning when other users may read the key file (like ssh, but not fatal)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        return f"{path}: key file is accessible by other users (mode {stat.S_IMODE(mode):04o}); chmod 600 it"
    return None


def generate_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: str | os.PathLike[str], key: bytes | None = None) -> None:
    """Write a (new random) key as 64 hex characters and a newline, mode 0600; never overwrites."""
    key = generate_key() if key is None else key
    if len(key) != KEY_BYTES or not any(key):
        raise ValueError(f"a key is {KEY_BYTES} bytes, not all zero")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: already exists; refusing to overwrite a key") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot create key file: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)


def key_id(key: bytes) -> str:
    """A short public name for a key (8 hex digits of a domain-separated hash): compare, don't reveal."""
    return hashlib.sha256(b"skein signing key id\x00" + key).hexdigest()[:8]


def timestamp_now(unix_s: float | None = None) -> int:
    """Signing timestamp (10 us ticks since 2015-01-01 UTC) of a Unix time (default: now)."""
    t = time.time() if unix_s is None else unix_s
    return max(int((t - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S), 0)


class Verdict(Enum):
    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"
    """Signed, but not with this key (or corrupted)."""
    REPLAYED = "replayed"
    """Correctly signed, but not newer than its stream's last frame, or a new stream too far behind."""


@dataclass
class SigningCounters:
    """What `LinkSigning.verify` decided, cumulative."""

    accepted: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0


class LinkSigning:
    """Signing state of one link (one peer key): our outgoing timestamp, the incoming streams.

    `clock` (Unix seconds) is injectable for tests; `window` is the new-stream tolerance in ticks."""

    def __init__(self, key: bytes, link_id: int = 0, *, clock: Callable[[], float] = time.time,
                 window: int = NEW_STREAM_WINDOW) -> None:
        if len(key) != KEY_BYTES or not any(key):
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, not all zero")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id must be in 0..255, got {link_id}")
        self._key = bytes(key)
        self.link_id = link_id
        self.window = window
        self._clock = clock
        self.timestamp = timestamp_now(clock())
        """Our timestamp: the last one we sent or the newest we accepted, whichever is larger."""
        self.streams: dict[tuple[int, int, int], int] = {}
        """(link id, system id, component id) -> last accepted timestamp."""
        self.counters = SigningCounters()

    def __repr__(self) -> str:  # never the key
        return f"LinkSigning(key_id={key_id(self._key)!r}, link_id={self.link_id})"

    @property
    def key_id(self) -> str:
        return key_id(self._key)

    def now(self) -> int:
        """Our current timestamp: the wall clock, or later if we have sent or accepted later ones."""
        return max(self.timestamp, timestamp_now(self._clock()))

    def next_timestamp(self) -> int:
        ts = max(self.timestamp + 1, timestamp_now(self._clock()))
        self.timestamp = ts
        return ts

    def signature(self, frame: bytes | bytearray) -> bytes:
        """The 13-byte signature block to append to `frame`: a MAVLink 2 frame (header with
        IFLAG_SIGNED set, payload, CRC)."""
        tail = _TAIL.pack(self.link_id, self.next_timestamp())[:7]
        return tail + hashlib.sha256(self._key + bytes(frame) + tail).digest()[:6]

    def verify(self, frame: bytes | bytearray) -> Verdict:
        """Judge one complete frame (MAVLink 1 or 2, CRC already checked) and count the verdict.
        Only an accepted frame changes the state (its stream's timestamp, our timestamp)."""
        c = self.counters
        if len(frame) < _MIN_SIGNED_FRAME or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
            c.unsigned += 1
            return Verdict.UNSIGNED
        body = bytes(frame[:-6])
        if not hmac.compare_digest(hashlib.sha256(self._key + body).digest()[:6], bytes(frame[-6:])):
            c.bad_signature += 1
            return Verdict.BAD_SIGNATURE
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self.streams.get(stream)
        if (ts <= last) if last is not None else (ts + self.window < self.now()):
            c.replayed += 1
            return Verdict.REPLAYED
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        c.accepted += 1
        return Verdict.ACCEPTED

    def attach(self, mav: Any, accept_unsigned: Callable[[int], bool] | None = None) -> None:
        """Sign with this state on a generated `MAVLink` instance (e.g. a mavutil connection's
        `conn.mav`): everything it packs is signed, and everything it decodes must pass `verify`,
        else the decoder raises MAVError("Invalid signature") (a BAD_DATA message with robust parsing).
        `accept_unsigned(msgid)` may let some unsigned message ids through (default: none); a frame
        with a bad signature or a replay is refused whatever it says.

        Only this instance changes (its `signing` and `check_signature` attributes). pymavlink's
        decoder returns frames of message ids it does not know before any signature check: those
        arrive unverified, as MAVLink_unknown."""
        adapter = _PymavlinkSigning(self, accept_unsigned)
        mav.signing = adapter
        mav.check_signature = adapter.check_signature


class _PymavlinkSigning:
    """Stands in for the generated module's `MAVLinkSigning` on one `MAVLink` instance, with the
    state and rules of a `LinkSigning`. The generated code reads `secret_key`, `sign_outgoing`,
    `link_id`, `timestamp` (and adds 1 to it after each signed frame), `allow_unsigned_callback` and
    the pymavlink counters."""

    def __init__(self, state: LinkSigning, accept_unsigned: Callable[[int], bool] | None) -> None:
        self._state = state
        self._accept_unsigned = accept_unsigned
        self._refused_signed = False
        self.secret_key: bytes | None = state._key
        self.sign_outgoing = True
        self.allow_unsigned_callback: Callable[[Any, int], bool] | None = self._allow_unsigned
        self.stream_timestamps = state.streams
        self.sig_count = self.badsig_count = self.goodsig_count = self.unsigned_count = self.reject_count = 0

    def __repr__(self) -> str:
        return f"<pymavlink signing by {self._state!r}>"

    @property
    def link_id(self) -> int:
        return self._state.link_id

    @link_id.setter
    def link_id(self, value: int) -> None:
        self._state.link_id = value

    @property
    def timestamp(self) -> int:
        return self._state.now()  # tied to the wall clock, not only +1 per frame

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._state.timestamp = max(self._state.timestamp, value)

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        ok = self._state.verify(msgbuf) is Verdict.ACCEPTED
        # pymavlink consults allow_unsigned_callback after a failed check too: that must not rescue it.
        self._refused_signed = not ok
        return ok

    def _allow_unsigned(self, mav: Any, msgid: int) -> bool:
        if self._refused_signed:
            self._refused_signed = False
            return False
        self._state.counters.unsigned += 1
        return self._accept_unsigned is not None and bool(self._accept_unsigned(msgid))


# --- python -m mavlink_dialect.signing ---------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="python -m mavlink_dialect.signing", description="MAVLink 2 signing keys for Skein.")
    sub = p.add_subparsers(dest="cmd", required=True)
    gen = sub.add_parser("keygen", help="write a new random key (64 hex characters, mode 0600); never overwrites")
    gen.add_argument("path")
    chk = sub.add_parser("check", help="validate a key file and print its key id (not the key)")
    chk.add_argument("path")
    args = p.parse_args(argv)
    try:
        if args.cmd == "keygen":
            write_key_file(args.path)
        key = load_key(args.path)
    except KeyFileError as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    verb = "wrote" if args.cmd == "keygen" else "ok"
    print(f"{verb} {args.path} (key id {key_id(key)})")
    warning = key_file_warning(args.path)
    if warning:
        print(f"{p.prog}: warning: {warning}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
