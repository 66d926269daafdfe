"""A room's keys and Zenoh configs for meeting through one router across buildings.

`write_bundle` makes what `coplanar keys` writes: a CA, a router certificate whose
subject-alt-names are the hosts the devices dial, one client certificate per identity
(CN = the id, EKU clientAuth), a usrpwd dictionary with random passwords, the router's
config with an access-control list generated from the roster, and one self-contained
client config per identity (its certificate, key, CA and password inline as base64 /
strings, so copying one file onto a device is all it takes).

The ACL is what makes a peer speak only for itself: Zenoh receivers can reject a
malformed message, but a well-formed Pose under bob's key from alice is indistinguishable
from bob's own; only the router, which knows who authenticated on each link, can drop it.
The rules (zenoh 1.10 has no per-user template, so there is one rule set per identity):

- peer u: put/delete only under coplanar/<room>/peer/u/**, plus seats and intersection
  (receivers ignore anyone but the leader they compute); the liveliness token
  coplanar/<room>/alive/u and nothing else in alive/; subscribe and query anywhere in its
  room and the depth service. zenoh-ext advanced publishers (hulls, the leader's seats and
  intersection) also declare a cache queryable and a liveliness token under
  `<key>/@adv/pub/<zid>/…`; `@adv` is a verbatim chunk that `**` does not match, so those
  are allowed explicitly, on u's own keys and seats/intersection only.
- worker w: queryables and replies only under coplanar/depth/**, its token under
  coplanar/depth/*/w.
- observer o (recorder, view): subscribes and queries the room and the depth service,
  publishes nothing, declares no token.
- replayer r (`coplanar replay`): may put and delete anything under coplanar/<room>/**,
  declare any token under coplanar/<room>/alive/*, and the history caches of its advanced
  publishers, in the room only (not the depth service: replay sends no depth traffic). It
  speaks for every peer of the room, which is what a replay is and what the ACL exists to
  forbid everyone else: give it to a replay into a router of its own, not to a device.
- everything else is denied (default_permission deny); the router's deliveries to a
  client (egress) are allowed within the room and the depth service.
Subjects need both the certificate CN and the usrpwd user name (fields of one subject are
ANDed by zenoh), so a stolen password without the key, or the key without the password,
matches no subject and gets only the default deny.
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from coplanar.shared.errors import UserError
from coplanar.shared.protocol import check_id, check_room

DEFAULT_ROUTER_PORT = 7447
CA_DAYS = 3650
LEAF_DAYS = 825  # the longest validity browsers and most TLS stacks accept for a leaf
# How fast a device notices the router again after it restarts: the first retry comes
# after period_init_ms and the wait grows to period_max_ms, so a restarted router is
# found within about a second instead of the default 1-4 s back-off.
RECONNECT_INIT_MS = 250
RECONNECT_MAX_MS = 1000
CONNECT_TIMEOUT_MS = 5000
# How long the router waits for room in a full queue before it drops a droppable message (a pose):
# zenoh's 1 ms default dropped poses whenever the router's process missed a few milliseconds of CPU
# (bench_router, 32 devices × 30 Hz on a shared 2-core box: lost in 7 of 10 runs, in 1 of 7 with
# 20 ms). A stuck client costs one such wait: zenoh then marks its queue congested and drops at once
# until it drains. Devices keep zenoh's default: a longer wait would hold a device's frame loop.
ROUTER_WAIT_BEFORE_DROP_US = 20_000

ROLES = ("peer", "worker", "observer", "replayer")


@dataclass(frozen=True)
class Roster:
    """Who may join a room, by role; ids are unique across roles (one certificate CN each)."""

    room: str
    peers: tuple[str, ...]
    workers: tuple[str, ...] = ()
    observers: tuple[str, ...] = ()
    replayers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        try:
            check_room(self.room)
            for i in self.ids():
                check_id(i, "identity")
        except ValueError as exc:
            raise UserError(f"{exc}; choose another room or id") from None
        seen: set[str] = set()
        for i in self.ids():
            if i in seen:
                raise UserError(f"identity {i!r} is listed twice; give every peer, worker and observer its own id")
            seen.add(i)
        if not self.peers:
            raise UserError("a room needs at least one peer; pass --peers ID [ID …]")

    def ids(self) -> list[str]:
        return [*self.peers, *self.workers, *self.observers, *self.replayers]

    def role(self, ident: str) -> str:
        if ident in self.peers:
            return "peer"
        if ident in self.workers:
            return "worker"
        if ident in self.replayers:
            return "replayer"
        return "observer"


# --- ACL -------------------------------------------------------------------------------------

_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_READ_MESSAGES = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]


def _room_keys(room: str) -> list[str]:
    # `**` stops at verbatim chunks, so the zenoh-ext `@adv` keys under the room need their own entry.
    return [f"coplanar/{room}/**", f"coplanar/{room}/**/@adv/**"]


def _depth_keys() -> list[str]:
    return ["coplanar/depth/**", "coplanar/depth/**/@adv/**"]


def _ingress_rules(roster: Roster, ident: str) -> list[dict]:
    """(What `ident` may send to the router) as ACL rules, ids prefixed with the identity."""
    room = roster.room
    role = roster.role(ident)
    rules = [{"id": f"{ident}-read", "messages": list(_READ_MESSAGES),
              "key_exprs": [*_room_keys(room), *_depth_keys()]}]
    if role == "peer":
        own = f"coplanar/{room}/peer/{ident}"
        leader_keys = [f"coplanar/{room}/seats", f"coplanar/{room}/intersection"]
        adv = [f"{own}/*/@adv/**", *(f"{k}/@adv/**" for k in leader_keys)]
        rules += [
            {"id": f"{ident}-publish", "messages": ["put", "delete", "reply"],
             "key_exprs": [f"{own}/**", *leader_keys]},
            {"id": f"{ident}-token", "messages": ["liveliness_token"],
             "key_exprs": [f"coplanar/{room}/alive/{ident}", *adv]},
            # The hull's and the leader's history caches answer late joiners.
            {"id": f"{ident}-cache", "messages": ["declare_queryable", "reply"], "key_exprs": adv},
        ]
    elif role == "replayer":
        room_keys = _room_keys(room)
        rules += [
            {"id": f"{ident}-publish", "messages": ["put", "delete"], "key_exprs": room_keys},
            # The recorded peers' tokens, and the liveliness tokens and cache queryables of the
            # advanced publishers it replays hulls, seats and intersections through.
            {"id": f"{ident}-token", "messages": ["liveliness_token"],
             "key_exprs": [f"coplanar/{room}/alive/*", f"coplanar/{room}/**/@adv/**"]},
            {"id": f"{ident}-cache", "messages": ["declare_queryable", "reply"],
             "key_exprs": [f"coplanar/{room}/**/@adv/**"]},
        ]
    elif role == "worker":
        rules += [
            {"id": f"{ident}-serve", "messages": ["declare_queryable", "reply"], "key_exprs": ["coplanar/depth/**"]},
            {"id": f"{ident}-token", "messages": ["liveliness_token"], "key_exprs": [f"coplanar/depth/*/{ident}"]},
        ]
    for r in rules:
        r.update(permission="allow", flows=["ingress"])
    return rules


def acl_config(roster: Roster) -> dict:
    """The router's `access_control` section: one subject, its rules and a policy per identity."""
    rules: list[dict] = [{
        # What the router may deliver to any member: everything within the room and depth service.
        "id": "deliver", "permission": "allow", "flows": ["egress"], "messages": list(_ALL_MESSAGES),
        "key_exprs": [*_room_keys(roster.room), *_depth_keys()],
    }]
    subjects: list[dict] = []
    policies: list[dict] = []
    for ident in roster.ids():
        own = _ingress_rules(roster, ident)
        rules += own
        subjects.append({"id": ident, "cert_common_names": [ident], "usernames": [ident]})
        policies.append({"id": ident, "rules": ["deliver", *(r["id"] for r in own)], "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --- X.509 -----------------------------------------------------------------------------------

@dataclass
class Pem:
    cert: bytes
    key: bytes


def _name(cn: str, org: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, org), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _now():
    # A minute back: a device whose clock is slightly behind still accepts a fresh certificate.
    return datetime.datetime.now(datetime.UTC) - datetime.timedelta(minutes=1)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_ca(room: str) -> tuple[object, object, Pem]:
    """A self-signed CA for one room (ECDSA P-256: rustls takes it, and keys are small and fast)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"coplanar {room} CA", f"coplanar room {room}")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(_now())
            .not_valid_after(_now() + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert, Pem(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_leaf(ca_key, ca_cert, cn: str, *, server_hosts: list[str] | None = None) -> Pem:
    """A certificate signed by the CA: a server one (SANs = hosts, serverAuth) or a client one (CN = id, clientAuth)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    org = ca_cert.subject.get_attributes_for_oid(x509.oid.NameOID.ORGANIZATION_NAME)[0].value
    eku = ExtendedKeyUsageOID.SERVER_AUTH if server_hosts is not None else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (x509.CertificateBuilder().subject_name(_name(cn, org)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(_now()).not_valid_after(_now() + datetime.timedelta(days=LEAF_DAYS))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, key_cert_sign=False,
                                            crl_sign=False, content_commitment=False, data_encipherment=False,
                                            key_agreement=False, encipher_only=False, decipher_only=False),
                              critical=True)
               .add_extension(x509.ExtendedKeyUsage([eku]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if server_hosts is not None:
        # verify_name_on_connect checks these, so both the DNS names and the IPs devices dial go in.
        builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in server_hosts]), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    return Pem(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


# --- configs ---------------------------------------------------------------------------------

def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _endpoint(host: str, port: int) -> str:
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"tls/[{host}]:{port}"
    except ValueError:
        pass
    return f"tls/{host}:{port}"


def router_config(roster: Roster, ca: Pem, server: Pem, *, port: int, dictionary_file: str,
                  listen_host: str = "0.0.0.0") -> dict:
    """The router's config: mTLS only (no plain TCP), usrpwd, the roster's ACL, no scouting."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/{listen_host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "timestamping": {"enabled": True},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {"root_ca_certificate_base64": _b64(ca.cert), "listen_certificate_base64": _b64(server.cert),
                        "listen_private_key_base64": _b64(server.key), "enable_mtls": True},
                "tx": {"queue": {"congestion_control": {"drop": {"wait_before_drop": ROUTER_WAIT_BEFORE_DROP_US}}}},
            },
            # A path relative to this file's folder: `coplanar router` resolves it (zenoh itself reads it
            # relative to the working directory).
            "auth": {"usrpwd": {"dictionary_file": dictionary_file}},
        },
        "access_control": acl_config(roster),
    }


def client_config(ident: str, ca: Pem, leaf: Pem, password: str, *, endpoints: list[str],
                  lease_ms: int | None = None) -> dict:
    """One device's config: a Zenoh client of the router over mTLS, its credentials, no multicast."""
    conf: dict = {
        "mode": "client",
        "connect": {"endpoints": endpoints,
                    # The first connection may wait this long for the router, then opening fails
                    # with a sentence (a refused link, a wrong password look the same: no router).
                    # A link lost later is retried for ever, at the retry periods below.
                    "timeout_ms": CONNECT_TIMEOUT_MS, "exit_on_failure": True,
                    "retry": {"period_init_ms": RECONNECT_INIT_MS, "period_max_ms": RECONNECT_MAX_MS,
                              "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "timestamping": {"enabled": True},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {"root_ca_certificate_base64": _b64(ca.cert), "connect_certificate_base64": _b64(leaf.cert),
                        "connect_private_key_base64": _b64(leaf.key), "verify_name_on_connect": True,
                        # Without it the client keeps its certificate to itself and the router refuses the link.
                        "enable_mtls": True},
            },
            "auth": {"usrpwd": {"user": ident, "password": password}},
        },
    }
    if lease_ms is not None:
        conf["transport"]["link"]["tx"] = {"lease": int(lease_ms)}
    return conf


@dataclass
class Bundle:
    """What write_bundle wrote, for the CLI's summary and the tests."""

    out: Path
    roster: Roster
    hosts: list[str]
    port: int
    files: dict[str, Path] = field(default_factory=dict)
    passwords: dict[str, str] = field(default_factory=dict)


def _write(path: Path, data: bytes | str, secret: bool) -> None:
    """Write a file; one with a secret is created 0600 from the start (never readable by others, not even briefly)."""
    raw = data.encode() if isinstance(data, str) else data
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(raw)


def _load_ca(out: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        cert_pem, key_pem = (out / "ca.pem").read_bytes(), (out / "ca.key").read_bytes()
        return (serialization.load_pem_private_key(key_pem, password=None), x509.load_pem_x509_certificate(cert_pem),
                Pem(cert_pem, key_pem))
    except (OSError, ValueError) as exc:
        raise UserError(f"{out}/ca.pem and ca.key do not hold a readable CA ({exc}); restore them or pass --new-ca "
                        "(every device then needs its new config)") from None


def _old_passwords(out: Path) -> dict[str, str]:
    path = out / "usrpwd.txt"
    if not path.is_file():
        return {}
    return dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)


def write_bundle(out: Path, roster: Roster, *, hosts: list[str], port: int = DEFAULT_ROUTER_PORT,
                 lease_ms: int | None = None, new_ca: bool = False) -> Bundle:
    """Write the CA, router and device certificates, the usrpwd dictionary and every config into `out`.

    A folder that already holds a CA keeps it, and keeps the certificate, key and password of
    every identity it already has (their devices' configs stay valid): adding a user is running
    it again with a longer roster, then restarting the router. An identity left out of the
    roster loses its place in the ACL and the dictionary. `new_ca` starts over.
    """
    out = Path(out)
    if not hosts:
        raise UserError("no router host given; pass --router-host with the name or address devices dial")
    if not 0 < port < 65536:
        raise UserError(f"router port {port} is not a TCP port; pass --port between 1 and 65535")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)  # the folder holds every device's secrets
    bundle = Bundle(out=out, roster=roster, hosts=list(hosts), port=port)
    keep = (out / "ca.key").exists() and not new_ca
    if keep:
        ca_key, ca_cert, ca = _load_ca(out)
    else:
        ca_key, ca_cert, ca = make_ca(roster.room)
    old_passwords = _old_passwords(out) if keep else {}
    server = make_leaf(ca_key, ca_cert, hosts[0], server_hosts=list(hosts))
    endpoints = [_endpoint(hosts[0], port)]

    def put(name: str, data: bytes | str, secret: bool) -> None:
        path = out / name
        _write(path, data, secret)
        bundle.files[name] = path

    if not keep:
        put("ca.pem", ca.cert, False)
        put("ca.key", ca.key, True)
    put("router.pem", server.cert, False)
    put("router.key", server.key, True)
    lines = []
    for ident in roster.ids():
        pem, key = out / f"{ident}.pem", out / f"{ident}.key"
        old = Pem(pem.read_bytes(), key.read_bytes()) \
            if keep and ident in old_passwords and pem.is_file() and key.is_file() else None
        # 24 random bytes: far beyond guessing, and URL/shell-safe so it can be typed if needed.
        password = old_passwords[ident] if old is not None else secrets.token_urlsafe(24)
        leaf = old if old is not None else make_leaf(ca_key, ca_cert, ident)
        bundle.passwords[ident] = password
        lines.append(f"{ident}:{password}")
        if old is None:
            put(f"{ident}.pem", leaf.cert, False)
            put(f"{ident}.key", leaf.key, True)
        put(f"{ident}.json5", json.dumps(client_config(ident, ca, leaf, password, endpoints=endpoints,
                                                       lease_ms=lease_ms), indent=2) + "\n", True)
    put("usrpwd.txt", "\n".join(lines) + "\n", True)
    put("router.json5", json.dumps(router_config(roster, ca, server, port=port, dictionary_file="usrpwd.txt"),
                                   indent=2) + "\n", True)
    put("roster.json", json.dumps({"room": roster.room, "peers": list(roster.peers),
                                   "workers": list(roster.workers), "observers": list(roster.observers),
                                   "replayers": list(roster.replayers),
                                   "router_hosts": list(hosts), "port": port}, indent=2) + "\n", False)
    return bundle
