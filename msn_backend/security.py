"""Enrolment and secure Zenoh sessions: TLS with client certificates, user/password, per-robot access control.

``enrol`` writes one directory: a CA, a certificate and key for the backend (the router), for its mapping node
and for every robot and viewer, one credential each, and a manifest of who is what. ``server_config`` turns it
into the router's Zenoh config (TLS only, client certificate and credentials required, access control by
certificate name and user name together); ``client_tls`` gives each client its part. A robot ``rK`` may publish
only ``<prefix>/rK/in/**`` and its own liveliness, and receive only its own outputs and the backend's liveliness;
only the backend publishes outputs and acks and answers queries; a viewer may only query.

Adapter code: it touches the file system and knows Zenoh's config schema; nothing in the core imports it.
"""

from __future__ import annotations

import datetime
import enum
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

MANIFEST = "secure.json"
CA_CERT, CA_KEY, USERS = "ca.pem", "ca.key", "users.txt"
BACKEND, MAPPING = "backend", "mapping"
CA_DAYS, LEAF_DAYS = 3650, 825


class Role(enum.StrEnum):
    BACKEND = "backend"
    MAPPING = "mapping"
    ROBOT = "robot"
    VIEWER = "viewer"


class SecurityError(RuntimeError):
    """A secure directory or identity that cannot be used; the message is one line naming what is wrong."""


@dataclass(frozen=True)
class Identity:
    """Who a session is: its certificate, key and credential, and the CA it trusts."""

    name: str
    role: Role
    ca: Path
    cert: Path
    key: Path
    user: str
    password: str


def _valid_name(name: str) -> str:
    # A robot's name is a key-expression segment and a certificate name: keep both unambiguous.
    if not name or not all(c.isalnum() or c in "-_" for c in name):
        raise SecurityError(f"{name!r}: a name may hold only letters, digits, '-' and '_'")
    return name


def _private(path: Path, data: bytes) -> None:
    """Written readable by its owner only (keys and credentials)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _pem_key(key) -> bytes:
    encoding, fmt = serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8
    return key.private_bytes(encoding, fmt, serialization.NoEncryption())


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _builder(subject: str, issuer: x509.Name, public_key, days: int) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
    )


def _new_ca(name: str):
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    usage = x509.KeyUsage(
        digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
        key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
        decipher_only=False,
    )  # fmt: skip
    cert = (
        _builder(name, subject, key.public_key(), CA_DAYS)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _new_leaf(ca_key, ca_cert: x509.Certificate, name: str, server: bool, hosts: list[str]):
    key = ec.generate_private_key(ec.SECP256R1())
    b = _builder(name, ca_cert.subject, key.public_key(), LEAF_DAYS).add_extension(
        x509.BasicConstraints(ca=False, path_length=None), critical=True
    )
    if server:
        alt: list[x509.GeneralName] = []
        for h in hosts:
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                alt.append(x509.DNSName(h))
        b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
    else:
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


def enrol(
    directory: str | Path,
    robots: list[str],
    viewers: list[str] = (),
    hosts: list[str] = ("localhost", "127.0.0.1"),
) -> Path:
    """Write a new secure directory (refusing one that exists). ``hosts``: the names and addresses the backend
    is reached at, for its certificate. Returns the directory."""
    d = Path(directory)
    if d.exists() and any(d.iterdir()):
        raise SecurityError(f"{d}: already exists and is not empty (enrol into a new directory)")
    names = [_valid_name(n) for n in [*robots, *viewers]]
    taken = {BACKEND, MAPPING}
    for n in names:
        if n in taken:
            raise SecurityError(f"{n!r}: named twice (backend and mapping are the service's own)")
        taken.add(n)
    if not robots:
        raise SecurityError("enrol at least one robot")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca_key, ca_cert = _new_ca("msn-backend CA")
    (d / CA_CERT).write_bytes(_pem_cert(ca_cert))
    _private(d / CA_KEY, _pem_key(ca_key))
    roles = {BACKEND: Role.BACKEND, MAPPING: Role.MAPPING}
    roles.update({r: Role.ROBOT for r in robots})
    roles.update({v: Role.VIEWER for v in viewers})
    users = []
    for name, role in roles.items():
        key, cert = _new_leaf(ca_key, ca_cert, name, role is Role.BACKEND, list(hosts))
        (d / f"{name}.pem").write_bytes(_pem_cert(cert))
        _private(d / f"{name}.key", _pem_key(key))
        password = secrets.token_urlsafe(24)
        _private(d / f"{name}.password", password.encode())
        users.append(f"{name}:{password}")
    _private(d / USERS, ("\n".join(users) + "\n").encode())
    manifest = {"roles": {n: r.value for n, r in roles.items()}, "hosts": list(hosts)}
    (d / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return d


def roles(directory: str | Path) -> dict[str, Role]:
    d = Path(directory)
    path = d / MANIFEST
    if not path.is_file():
        raise SecurityError(f"{d}: not a secure directory (no {MANIFEST}; make one with 'msn-backend secure init')")
    try:
        return {n: Role(r) for n, r in json.loads(path.read_text())["roles"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise SecurityError(f"{path}: unreadable manifest ({exc})") from None


def identity(directory: str | Path, name: str) -> Identity:
    """The identity ``name`` of a secure directory, every file checked: it exists, the key is the certificate's
    and the certificate is the CA's. Each failure is one line naming the file."""
    d = Path(directory)
    known = roles(d)
    if name not in known:
        raise SecurityError(f"{d}: no identity {name!r} (enrolled: {', '.join(sorted(known))})")
    ca, cert, key, pw = d / CA_CERT, d / f"{name}.pem", d / f"{name}.key", d / f"{name}.password"
    for path, what in [(ca, "CA certificate"), (cert, "certificate"), (key, "private key"), (pw, "password")]:
        if not path.is_file():
            raise SecurityError(f"{path}: {what} of {name!r} not found")
    try:
        ca_cert = x509.load_pem_x509_certificate(ca.read_bytes())
        own = x509.load_pem_x509_certificate(cert.read_bytes())
        private = serialization.load_pem_private_key(key.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{d}: a certificate or key of {name!r} cannot be read ({exc})") from None
    if private.public_key().public_numbers() != own.public_key().public_numbers():
        raise SecurityError(f"{key}: this key does not belong to {cert.name}")
    try:
        own.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, Exception) as exc:  # noqa: BLE001 - InvalidSignature and friends
        raise SecurityError(f"{cert}: not signed by the CA in {ca} ({type(exc).__name__})") from None
    password = pw.read_text().strip()
    users = d / USERS
    if users.is_file() and os.access(users, os.R_OK):  # the enrolment's own directory (a robot's copy lacks it)
        enrolled = dict(line.split(":", 1) for line in users.read_text().splitlines() if ":" in line)
        if enrolled.get(name) != password:
            raise SecurityError(f"{pw}: not the password enrolled for {name!r} (in {users})")
    return Identity(name, known[name], ca, cert, key, name, password)


def client_tls(ident: Identity) -> dict:
    """The part of a client's Zenoh config that makes it this identity (TLS with its certificate, its
    credential)."""
    return {
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ident.ca),
                    "connect_certificate": str(ident.cert),
                    "connect_private_key": str(ident.key),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"user": ident.user, "password": ident.password}},
        }
    }


def _rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}


def access_control(directory: str | Path, prefix: str = "msn") -> dict:
    """Zenoh ``access_control`` for the router: deny by default; each subject is one certificate name and the
    same user name (both must match). Flows are the router's: ingress is what a client sends it."""
    alive = f"{prefix}/backend/alive"
    queries = [f"{prefix}/backend/{q}" for q in ("state", "graph", "render", "map", "cloud")]
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for name, role in roles(directory).items():
        if role is Role.BACKEND:
            continue  # the router's own session: access control filters its faces, not itself
        own: list[dict] = [
            # Everyone may see whether the backend is alive.
            _rule(f"{name}-alive-in", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], [alive]),
            _rule(f"{name}-alive-out", ["liveliness_token"], ["egress"], [alive]),
        ]
        if role is Role.ROBOT:
            base = f"{prefix}/{name}"
            own += [
                _rule(f"{name}-in", ["put"], ["ingress"], [f"{base}/in/**"]),
                _rule(f"{name}-token", ["liveliness_token"], ["ingress"], [f"{base}/alive/**"]),
                _rule(f"{name}-out-sub", ["declare_subscriber"], ["ingress"], [f"{base}/out/**"]),
                _rule(f"{name}-out", ["put"], ["egress"], [f"{base}/out/**"]),
            ]
        elif role is Role.VIEWER:
            own += [
                _rule(f"{name}-query", ["query"], ["ingress"], queries),
                _rule(f"{name}-reply", ["reply"], ["egress"], queries),
            ]
        elif role is Role.MAPPING:
            maps = [f"{prefix}/backend/{q}" for q in ("render", "map", "cloud")]
            inputs = [f"{prefix}/*/in/keyframe", f"{prefix}/*/out/poses", f"{prefix}/*/out/submaps"]
            own += [
                _rule("mapping-sub", ["declare_subscriber"], ["ingress"], inputs),
                _rule("mapping-feed", ["put"], ["egress"], inputs),
                _rule("mapping-queryable", ["declare_queryable"], ["ingress"], maps),
                _rule("mapping-asked", ["query"], ["egress"], maps),
                _rule("mapping-answers", ["reply"], ["ingress"], maps),
                _rule("mapping-token", ["liveliness_token"], ["ingress"], [f"{prefix}/backend/alive_mapping"]),
                _rule("mapping-events", ["put"], ["ingress"], [f"{prefix}/*/out/events"]),
                _rule("mapping-state", ["query"], ["ingress"], [f"{prefix}/backend/state"]),
                _rule("mapping-state-reply", ["reply"], ["egress"], [f"{prefix}/backend/state"]),
            ]
        rules += own
        subjects.append({"id": name, "cert_common_names": [name], "usernames": [name]})
        policies.append({"rules": [r["id"] for r in own], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def server_config(directory: str | Path, listen: list[str], prefix: str = "msn") -> dict:
    """The backend router's Zenoh config: TLS only on ``listen``, client certificates and credentials
    required, access control on, scouting off."""
    d = Path(directory)
    me = identity(d, BACKEND)
    for ep in listen:
        if not ep.startswith("tls/"):
            raise SecurityError(f"{ep}: a secure backend listens on tls/ endpoints only")
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(me.ca),
                    "listen_certificate": str(me.cert),
                    "listen_private_key": str(me.key),
                    "enable_mtls": True,
                },
            },
            "auth": {"usrpwd": {"user": me.user, "password": me.password, "dictionary_file": str(d / USERS)}},
        },
        "access_control": access_control(d, prefix),
    }
