"""Bus security with Zenoh's own mechanisms: TLS links with mutual authentication against one run's
certificate authority, and Zenoh's access control by certificate common name.

Generic on purpose: a role is a name (`plant`, `wind`, ...), a certificate's common name is
``skein-<role>``, and who may publish where is a table that the caller gives (the plant names the
wind keys only; the ground's table lives on the ground side).

A certificate directory (made by the ground side) holds ``ca.pem`` and ``<role>.pem`` /
``<role>.key`` per role. It must be private: the directory mode 0700 and the keys 0600 (no group
or other bits), or nothing opens. Keys are read by Zenoh from their paths; Skein only checks that
they parse, and never prints or logs them."""

from __future__ import annotations

import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from sitl_plant.bus.envelope import BusConfigError
from sitl_plant.common.validate import is_loopback

CN_PREFIX = "skein-"
"""A role's certificate has the common name ``skein-<role>``."""

ROUTER_ROLE = "router"
"""A router forwards what its clients may send: the router enforces the table on its clients, and
every node takes from a router's link what the table allows any role to send."""


def common_name(role: str) -> str:
    return f"{CN_PREFIX}{role}"


@dataclass(frozen=True)
class BusTls:
    """The files of one process's TLS identity: the run's authority, its certificate and its key."""

    ca: Path
    cert: Path
    key: Path

    def zenoh_tls(self) -> dict[str, object]:
        """`transport/link/tls` of a Zenoh configuration: mutual TLS, names checked on connect."""
        return {"root_ca_certificate": str(self.ca), "enable_mtls": True, "verify_name_on_connect": True,
                "listen_certificate": str(self.cert), "listen_private_key": str(self.key),
                "connect_certificate": str(self.cert), "connect_private_key": str(self.key)}


def _private(path: Path, what: str, mode_mask: int) -> None:
    try:
        st = path.stat()
    except OSError as exc:
        raise BusConfigError(f"{what} {path}: {exc.strerror or exc}") from None
    if st.st_mode & mode_mask:
        raise BusConfigError(f"{what} {path} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                             f"make it {'0700' if path.is_dir() else '0600'}")


def _check_pem(path: Path, marker: bytes, what: str) -> None:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BusConfigError(f"{what} {path}: {exc.strerror or exc}") from None
    if b"-----BEGIN " not in data or marker not in data:
        raise BusConfigError(f"{what} {path} is not a PEM file of the expected kind")


def load_tls(certs_dir: str | os.PathLike[str] | None = None, role: str | None = None,
             cert: str | None = None, key: str | None = None, ca: str | None = None) -> BusTls:
    """A process's TLS identity: from a certificate directory and its role, or from its own files
    (`cert`, `key`, `ca`, each overriding the directory's). Missing, unreadable, corrupt or
    non-private files raise BusConfigError (one line, never the key)."""
    d = Path(certs_dir) if certs_dir is not None else None
    if d is not None:
        if not d.is_dir():
            raise BusConfigError(f"bus certificates: {d} is not a directory (a run's certificate directory)")
        _private(d, "bus certificates: directory", stat.S_IRWXG | stat.S_IRWXO)
    if (cert is None or key is None or ca is None) and d is None:
        raise BusConfigError("bus certificates: give --bus-certs DIR, or all of --bus-cert, --bus-key and --bus-ca")
    if d is not None and role is None and (cert is None or key is None):
        raise BusConfigError("bus certificates: no role to pick a certificate from the directory")
    tls = BusTls(ca=Path(ca) if ca else d / "ca.pem",  # type: ignore[operator]
                 cert=Path(cert) if cert else d / f"{role}.pem",  # type: ignore[operator]
                 key=Path(key) if key else d / f"{role}.key")  # type: ignore[operator]
    _check_pem(tls.ca, b"CERTIFICATE", "bus certificates: authority")
    _check_pem(tls.cert, b"CERTIFICATE", "bus certificates: certificate")
    _private(tls.key, "bus certificates: key", stat.S_IRWXG | stat.S_IRWXO)
    _check_pem(tls.key, b"PRIVATE KEY", "bus certificates: key")
    return BusTls(tls.ca.resolve(), tls.cert.resolve(), tls.key.resolve())


# --- where the traffic may go -------------------------------------------------------------------------

def endpoint_host(endpoint: str) -> str:
    """`tcp/HOST:PORT` (or `tls/[::1]:PORT`, with `#...` options) -> HOST."""
    addr = endpoint.split("/", 1)[1].split("#", 1)[0]
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def exposed_endpoints(endpoints: Sequence[str]) -> list[str]:
    """The endpoints that are not on loopback (for a plain-TCP bus these need --insecure-bus)."""
    return [ep for ep in endpoints if not is_loopback(endpoint_host(ep))]


# --- access control -------------------------------------------------------------------------------------

DECLARATIONS = ["declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
"""What every role of the run may declare, anywhere under the run's prefix (Zenoh's message names)."""


def access_control(prefix: str, publishers: Mapping[str, Sequence[str]], roles: Sequence[str]) -> dict[str, object]:
    """Zenoh's `access_control` section for one node: deny by default; every role of the run (by its
    certificate's common name) may declare subscribers and liveliness tokens under `prefix`/**; a
    put or delete comes in on key expression K only from the roles `publishers[K]` (and from a
    router, which enforces the same table on its own clients); this node's own puts may go out to
    any role. A peer of another authority never gets a link at all (mutual TLS)."""
    everyone = sorted({*roles, ROUTER_ROLE, *(r for rs in publishers.values() for r in rs)})
    subjects = [{"id": f"role-{r}", "cert_common_names": [common_name(r)]} for r in everyone]
    rules: list[dict[str, object]] = [
        {"id": "declare", "messages": DECLARATIONS, "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": [f"{prefix}/**"]},
        {"id": "send", "messages": ["put", "delete"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{prefix}/**"]},
    ]
    policies: list[dict[str, object]] = [
        {"id": "everyone", "rules": ["declare", "send"], "subjects": [f"role-{r}" for r in everyone]}]
    for i, (key, who) in enumerate(publishers.items()):
        rules.append({"id": f"publish-{i}", "messages": ["put", "delete"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [key]})
        policies.append({"id": f"publishers-{i}", "rules": [f"publish-{i}"],
                         "subjects": [f"role-{r}" for r in sorted({*who, ROUTER_ROLE})]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
