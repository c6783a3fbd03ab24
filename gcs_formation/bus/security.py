"""The ground's side of bus security: a run's certificate authority and one certificate per role
(`gcs-formation keys DIR`), and the roles' rights on the station's keys (Zenoh access control).

Who may publish what (every other put is refused by Zenoh, on the receiving node or the router):

    wind/*                 the wind service
    leader/trajectory      operators (the station is the one that applies it)
    formation/offsets      operators
    command                operators: a plant's certificate cannot land the fleet
    status, reply          the station
    leader/state           the station (shard 0 to the other shards)

The private keys never leave the directory (mode 0700, files 0600); nothing prints them."""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from gcs_formation.bus.keys import StationKeys
from sitl_plant.bus.envelope import BusConfigError
from sitl_plant.bus.tls import ROUTER_ROLE, access_control, common_name

ROLES = ("station", "plant", "wind", "operator", ROUTER_ROLE)
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")
VALID_DAYS = 30


def ground_publishers(run_id: str) -> dict[str, list[str]]:
    keys = StationKeys(run_id)
    return {f"{keys.prefix}/wind/*": ["wind"], keys.trajectory: ["operator"], keys.offsets: ["operator"],
            keys.command: ["operator"], keys.status: ["station"], keys.reply: ["station"],
            f"{keys.prefix}/leader/state": ["station"]}


STATION_PEERS = ("operator", ROUTER_ROLE, "station", "wind")
"""The roles whose links to the station are expected (a plant talks to the wind service, never to it)."""


def expected_station_peer(auth_identifier: str) -> bool:
    """Whether a link's certificate common name is one of the roles the station expects to be linked to."""
    return auth_identifier in {common_name(r) for r in STATION_PEERS}


def ground_acl(run_id: str) -> dict[str, Any]:
    """The access control of every ground process (station, wind service, operator, router)."""
    return access_control(StationKeys(run_id).prefix, ground_publishers(run_id), ROLES)


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def make_authority(directory: str | os.PathLike[str], hosts: Sequence[str] = (), roles: Sequence[str] = ROLES,
                   authority_name: str = "skein run authority") -> Path:
    """A new certificate authority and a certificate + key per role in `directory` (created mode
    0700; it must not exist or be empty). Each certificate names its role (CN skein-<role>) and the
    hosts it may be reached at (localhost and loopback, plus `hosts`). Returns the directory."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(directory)
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise BusConfigError(f"keys: {d} exists and is not an empty directory (never overwritten)")
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys([*DEFAULT_HOSTS, *hosts]):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not h or any(c.isspace() or c in "/:," for c in h):
                raise BusConfigError(f"keys: --host {h!r} is not a host name or address") from None
            names.append(x509.DNSName(h))
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(k: ec.EllipticCurvePrivateKey) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=VALID_DAYS)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name(authority_name)).issuer_name(name(authority_name))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_private(d / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(common_name(role))).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(d / f"{role}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write_private(d / f"{role}.key", pem_key(key))
    # The authority's own key is not kept: no one can sign another certificate for this run.
    return d


@contextlib.contextmanager
def temporary_authority(hosts: Sequence[str] = ()) -> Iterator[Path]:
    """A run's authority in a private temporary directory, deleted on leaving (error, Ctrl-C, and
    SIGTERM once the caller turns it into an exception)."""
    d = Path(tempfile.mkdtemp(prefix="skein-bus-"))  # mode 0700
    try:
        make_authority(d, hosts)
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)
