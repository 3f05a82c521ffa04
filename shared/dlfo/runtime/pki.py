"""A development certificate authority for mutual TLS between dlfo hosts and services.

``make_dev_pki`` creates (or reuses) a CA in a folder and issues one certificate per
service identity. The certificate's subject common name (CN) *is* the identity: a Zenoh
router with ``enable_mtls`` reads it from the TLS link and matches it against the
``cert_common_names`` of its access-control subjects (``deploy/zenoh/robot-secure.json5``,
generated from the service graph :mod:`dlfo.runtime.graph` by ``dlfo acl generate``).
Every certificate carries the subject alternative names ``localhost`` and ``127.0.0.1``
plus the host names and addresses given, so a router's certificate verifies when a
client connects to any of them (``verify_name_on_connect``).

It also writes one Zenoh client configuration per identity, ``<out>/zenoh/<name>.json5``,
to pass to a service as ``--set bus.zenoh_config=<out>/zenoh/<name>.json5``.

Command line::

    python -m dlfo.runtime.pki --out deploy/security/pki --host robot.local --host 192.168.1.20

This is a development PKI: keys are unencrypted files (mode 0600) and the CA key lies next
to the certificates. Move ``ca.key`` off the robot once the certificates are issued.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dlfo.runtime.graph import ROLES, ROUTER_IDENTITIES

#: The identities of a dlfo deployment: one per router and per role of the service graph
#: (each service, the operator's and the read-only tools, teleop).
DEFAULT_SERVICES: tuple[str, ...] = (*ROUTER_IDENTITIES.values(), *(r.name for r in ROLES))
DEFAULT_OUT_DIR = Path("deploy/security/pki")
#: Names every certificate is valid for, besides the hosts given.
LOCAL_NAMES: tuple[str, ...] = ("localhost", "127.0.0.1")
CA_COMMON_NAME = "dlfo development CA"
CA_VALID_DAYS = 3650
CERT_VALID_DAYS = 825
#: Tolerated clock skew between the machine issuing certificates and the robot [s].
BACKDATE_S = 300
CA_CERT, CA_KEY = "ca.pem", "ca.key"
_CN_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


class PkiError(ValueError):
    """A service name, host name or PKI folder that cannot be used."""


@dataclass(frozen=True)
class IssuedIdentity:
    """Files of one issued identity (paths as written into its Zenoh config)."""

    name: str
    certificate: Path
    private_key: Path
    zenoh_config: Path


def _check_name(name: str) -> str:
    if not name or not set(name) <= _CN_CHARS:
        raise PkiError(f"service name {name!r} must be non-empty and use only letters, digits, '_', '-', '.'")
    return name


def _san_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    entries: list[x509.GeneralName] = []
    seen: set[str] = set()
    for host in (*LOCAL_NAMES, *hosts):
        host = host.strip()
        if not host or host in seen:
            continue
        seen.add(host)
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if any(c.isspace() or c in "/:" for c in host):
                raise PkiError(f"host {host!r} is neither an IP address nor a DNS name") from None
            entries.append(x509.DNSName(host))
    return entries


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _load_or_create_ca(out: Path, now: dt.datetime) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    cert_path, key_path = out / CA_CERT, out / CA_KEY
    if cert_path.exists() != key_path.exists():
        raise PkiError(f"{out} holds only one of {CA_CERT} and {CA_KEY}; remove it or restore the other")
    if cert_path.exists():
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise PkiError(f"{key_path} is not an EC private key")
        return cert, key
    key = ec.generate_private_key(ec.SECP256R1())
    # A distinct name per CA, so a certificate of another CA reads as "unknown issuer".
    ca_name = f"{CA_COMMON_NAME} {secrets.token_hex(4)}"
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(seconds=BACKDATE_S))
        .not_valid_after(now + dt.timedelta(days=CA_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_private(key_path, _key_pem(key))
    return cert, key


def _issue(
    name: str,
    sans: list[x509.GeneralName],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    now: dt.datetime,
    valid_days: int,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(seconds=BACKDATE_S))
        .not_valid_after(now + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True
        )
        # Routers are TLS servers to their clients and TLS clients to other routers.
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def client_tls_config(ca: str, certificate: str, private_key: str) -> dict:
    """The ``transport/link/tls`` tree of a Zenoh session that connects with this identity."""
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": ca,
                    "connect_certificate": certificate,
                    "connect_private_key": private_key,
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                }
            }
        }
    }


def make_dev_pki(
    out_dir: str | os.PathLike = DEFAULT_OUT_DIR,
    services: Sequence[str] = DEFAULT_SERVICES,
    hosts: Sequence[str] = (),
    *,
    valid_days: int = CERT_VALID_DAYS,
    absolute_paths: bool = False,
) -> list[IssuedIdentity]:
    """Create the CA in ``out_dir`` (or reuse the one there) and issue one certificate per service.

    Writes ``ca.pem``/``ca.key``, ``<name>.pem``/``<name>.key`` and ``zenoh/<name>.json5``
    for each name in ``services`` (existing certificates of those names are replaced).
    ``hosts`` are extra subject alternative names (DNS names or IP addresses) of every
    certificate. Paths inside the Zenoh configs are written as ``out_dir`` was given
    (relative paths resolve against the working directory of the process that reads the
    config, normally the repository root) unless ``absolute_paths`` is true.
    """
    if not services:
        raise PkiError("give at least one service name")
    if valid_days <= 0:
        raise PkiError(f"valid_days must be positive, got {valid_days}")
    names = [_check_name(s) for s in services]
    sans = _san_entries(hosts)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "zenoh").mkdir(exist_ok=True)
    base = out.resolve() if absolute_paths else out
    now = dt.datetime.now(dt.UTC)
    ca_cert, ca_key = _load_or_create_ca(out, now)
    issued = []
    for name in names:
        cert, key = _issue(name, sans, ca_cert, ca_key, now, valid_days)
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(out / f"{name}.key", _key_pem(key))
        conf = client_tls_config(str(base / CA_CERT), str(base / f"{name}.pem"), str(base / f"{name}.key"))
        conf_path = out / "zenoh" / f"{name}.json5"
        conf_path.write_text(f"// Zenoh client TLS identity '{name}' (generated by dlfo.runtime.pki)\n"
                             + json.dumps(conf, indent=2) + "\n")
        issued.append(IssuedIdentity(name, base / f"{name}.pem", base / f"{name}.key", conf_path))
    return issued


def main(argv: list[str] | None = None) -> int:
    """``python -m dlfo.runtime.pki``: see the module docstring."""
    p = argparse.ArgumentParser(prog="python -m dlfo.runtime.pki", description="create a development PKI for dlfo")
    p.add_argument("--out", default=str(DEFAULT_OUT_DIR), help=f"output folder (default {DEFAULT_OUT_DIR})")
    p.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="extra subject alternative name of every certificate (repeatable)")
    p.add_argument("--service", action="append", default=[], metavar="NAME",
                   help="identity to issue (repeatable; default: all dlfo identities)")
    p.add_argument("--days", type=int, default=CERT_VALID_DAYS, help="certificate lifetime [days]")
    p.add_argument("--absolute", action="store_true", help="write absolute paths into the Zenoh configs")
    args = p.parse_args(argv)
    try:
        issued = make_dev_pki(args.out, args.service or DEFAULT_SERVICES, args.host,
                              valid_days=args.days, absolute_paths=args.absolute)
    except PkiError as exc:
        print(f"dlfo.runtime.pki: {exc}", file=sys.stderr)
        return 2
    for ident in issued:
        print(f"{ident.name}: {ident.certificate} (client config {ident.zenoh_config})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
