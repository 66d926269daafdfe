"""`coplanar keys` + `coplanar router`: TLS, usrpwd and the ACL on real processes over loopback.

Everything is real: certificates from `coplanar keys`, a `coplanar router` process with the
generated router.json5 (listening on tls/127.0.0.1:<free port>), Zenoh client sessions
opened from the generated device configs, and `coplanar peer` processes.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from coplanar.peer.router import ANONYMOUS, DenialCounter
from coplanar.shared.net import free_ports, wait_listening
from coplanar.shared.procs import stop_processes, wait_until
from coplanar.shared.protocol import Pose, key_alive, key_pose
from coplanar.shared.security import Roster, acl_config, write_bundle

ROOT = Path(__file__).resolve().parents[1]
ROOM = "sec"

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("keys") / "room"
    (port,) = free_ports(1)
    result = subprocess.run([sys.executable, "-m", "coplanar", "keys", ROOM, "--peers", "alice", "bob", "carol",
                             "--workers", "gpu1", "--observers", "rec", "--router-host", "127.0.0.1",
                             "--router-host", "localhost", "--port", str(port), "--out", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    return out, port


def on_own_port(keys: tuple[Path, int], tmp_path: Path) -> tuple[Path, int]:
    """The room's bundle, copied, with a port of this test's own in every config: a router the last
    test stopped may leave its port unusable for a while (connections in TIME_WAIT when the router's
    side closed first, which a loaded box makes likely), and its successor on the same port failed."""
    out, old = keys
    (port,) = free_ports(1)
    copy = tmp_path / "keys"
    subprocess.run(["cp", "-a", str(out), str(copy)], check=True)
    for conf in copy.glob("*.json5"):
        conf.write_text(conf.read_text().replace(f"127.0.0.1:{old}", f"127.0.0.1:{port}"))
    return copy, port


def start_router(keys_dir: Path, port: int, stats: Path | None = None, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "coplanar", "router", "--config", str(keys_dir / "router.json5"),
           "--listen", f"tls/127.0.0.1:{port}", *extra]
    if stats is not None:
        cmd += ["--stats-json", str(stats)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "listening on" in line, line + proc.stderr.read()
    return proc


def client(keys_dir: Path, ident: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(keys_dir / f"{ident}.json5")))


def test_keys_writes_certificates_configs_and_secrets_0600(keys):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out, port = keys
    for secret in ["ca.key", "router.key", "usrpwd.txt", "router.json5", "alice.key", "alice.json5", "gpu1.json5"]:
        assert stat.S_IMODE(os.stat(out / secret).st_mode) == 0o600, secret
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o700
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    alice = x509.load_pem_x509_certificate((out / "alice.pem").read_bytes())
    assert alice.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "alice"
    assert list(alice.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == \
        [ExtendedKeyUsageOID.CLIENT_AUTH]
    conf = json.loads((out / "alice.json5").read_text())
    assert conf["mode"] == "client" and conf["connect"]["endpoints"] == [f"tls/127.0.0.1:{port}"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    users = dict(line.split(":", 1) for line in (out / "usrpwd.txt").read_text().split())
    assert set(users) == {"alice", "bob", "carol", "gpu1", "rec"}
    assert conf["transport"]["auth"]["usrpwd"] == {"user": "alice", "password": users["alice"]}
    assert len(set(users.values())) == 5


def test_adding_a_user_keeps_the_ca_and_everyone_elses_credentials(keys, tmp_path):
    out, port = keys
    copy = tmp_path / "room"
    subprocess.run(["cp", "-a", str(out), str(copy)], check=True)
    before = {f: (copy / f).read_bytes() for f in ["ca.pem", "alice.pem", "alice.key"]}
    old_pw = (copy / "usrpwd.txt").read_text().split()
    roster = Roster(ROOM, ("alice", "bob", "carol", "dave"), ("gpu1",), ("rec",))
    bundle = write_bundle(copy, roster, hosts=["127.0.0.1"], port=port)
    assert all((copy / f).read_bytes() == data for f, data in before.items())
    assert set(old_pw) <= set((copy / "usrpwd.txt").read_text().split()) and "dave.json5" in bundle.files
    assert "dave" in {s["id"] for s in json.loads((copy / "router.json5").read_text())["access_control"]["subjects"]}


def test_bad_roster_is_one_sentence(tmp_path):
    result = subprocess.run([sys.executable, "-m", "coplanar", "keys", ROOM, "--peers", "alice", "alice",
                             "--out", str(tmp_path / "k")], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "listed twice" in result.stderr and result.stderr.count("\n") == 1


@pytest.mark.parametrize("detail", [False, True], ids=["counted", "per-identity"])
def test_the_acl_lets_a_peer_speak_only_for_itself(keys, tmp_path, detail):
    """alice's credentials on bob's pose key and bob's token: dropped at the router; alice's own traffic flows."""
    out, port = on_own_port(keys, tmp_path)
    stats = tmp_path / "router.json"
    router = start_router(out, port, stats, *(["--deny-detail"] if detail else []))
    sessions = []
    try:
        alice, carol = client(out, "alice"), client(out, "carol")
        sessions += [alice, carol]
        got: list[tuple[str, str]] = []
        lock = threading.Lock()

        def take(kind):
            def cb(sample):
                with lock:
                    got.append((kind, str(sample.key_expr)))
            return cb

        subs = [carol.declare_subscriber(f"coplanar/{ROOM}/**", take("put")),
                carol.liveliness().declare_subscriber(f"coplanar/{ROOM}/alive/*", take("alive"), history=True)]

        def pose(peer: str, seq: int) -> bytes:
            return Pose(peer=peer, seq=seq, t=time.time(), state="ok", p=(0.0, 0.3, 0.5), q=(0.0, 0.0, 0.0, 1.0),
                        scaled=True, mode="collaboration", seat=0, theta=0.0).encode()

        spoofed = alice.liveliness().declare_token(key_alive(ROOM, "bob"))
        own = alice.liveliness().declare_token(key_alive(ROOM, "alice"))
        # Repeat until alice's own pose is through (a put right after a declaration can miss it).
        seq = 0

        def flowed():
            nonlocal seq
            seq += 1
            alice.put(key_pose(ROOM, "bob"), pose("bob", seq))
            alice.put(key_pose(ROOM, "alice"), pose("alice", seq))
            with lock:
                return ("put", key_pose(ROOM, "alice")) in got and ("alive", key_alive(ROOM, "alice")) in got

        assert wait_until(flowed, 10.0, 0.05), got
        for _ in range(20):
            alice.put(key_pose(ROOM, "bob"), pose("bob", seq))
        time.sleep(0.3)
        with lock:
            seen = set(got)
        assert ("put", key_pose(ROOM, "bob")) not in seen and ("alive", key_alive(ROOM, "bob")) not in seen
        for s in subs:
            s.undeclare()
        spoofed.undeclare()
        own.undeclare()
    finally:
        for s in sessions:
            s.close()
        router.send_signal(signal.SIGTERM)
        _, err = router.communicate(timeout=10)
    counts = json.loads(stats.read_text())["denials"]
    if detail:
        # Every spoofed put is counted, and the token; carol and nobody else denied.
        assert counts.get("alice", 0) >= 22 and set(counts) == {"alice"}, counts
        assert err.count("denied alice:") == 1, err  # logged once per identity per minute
    else:
        # zenoh names nobody at this level: every dropped message is counted, logged once a minute.
        assert counts.get(ANONYMOUS, 0) >= 22 and set(counts) == {ANONYMOUS}, counts
        assert err.count("denied 1 message so far") == 1 and err.count("denied") == 1, err


def test_refused_links_say_so_naming_the_config(keys, tmp_path):
    """No credentials, a wrong password, another CA's certificate: refused; the peer says why in one sentence."""
    out, port = on_own_port(keys, tmp_path)
    router = start_router(out, port)
    base = json.loads((out / "alice.json5").read_text())
    bare = json.loads(json.dumps(base))
    del bare["transport"]["auth"]
    for k in ["connect_certificate_base64", "connect_private_key_base64"]:
        del bare["transport"]["link"]["tls"][k]
    wrong = json.loads(json.dumps(base))
    wrong["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    other = tmp_path / "other"
    write_bundle(other, Roster(ROOM, ("alice",)), hosts=["127.0.0.1"], port=port)
    configs = {"bare": bare, "wrong": wrong}
    paths = {name: tmp_path / f"{name}.json5" for name in configs}
    for name, conf in configs.items():
        paths[name].write_text(json.dumps(conf))
    paths["other_ca"] = other / "alice.json5"
    room = ROOT / ".cache" / "coplanar" / "test-rooms" / "room-a-45"
    _render(room, "room-a")
    procs = {name: subprocess.Popen([sys.executable, "-m", "coplanar", "peer", "--id", "alice", "--source", str(room),
                                     "--tracker", "groundtruth", "--room", ROOM, "--duration", "2",
                                     "--config", str(path)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, text=True)
             for name, path in paths.items()}
    try:
        for name, p in procs.items():
            _, err = p.communicate(timeout=40)
            assert p.returncode == 2, (name, err)
            lines = [line for line in err.splitlines() if line.startswith("coplanar peer:")]
            assert len(lines) == 1 and "Traceback" not in err, (name, err)
            assert str(paths[name]) in lines[0] and f"tls/127.0.0.1:{port}" in lines[0], (name, lines[0])
            assert "refused the link" in lines[0]
    finally:
        stop_processes([*procs.values(), router])


def _render(path: Path, name: str) -> None:
    from coplanar.shared.sim import render_room, room_spec

    render_room(room_spec(name, frames=45), path)


def test_denial_counter_tells_cache_evaluations_from_denials():
    """zenoh evaluates all nine actions when it first caches a key; only the later decisions are messages."""
    logged: list[str] = []
    c = DenialCounter(period_s=60, emit=logged.append, detail=True)
    t = "TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor::access_control: "
    subject = "Interface(lo)+CertCommonName(alice)+Username(alice)+Transport(Tls)+abc123"
    c.feed(t + "ACL (ingress): caching permissions for `coplanar/r/peer/bob/pose` ...")
    c.feed(t + f"abc123 on {subject} is unauthorized to Put (ingress) on coplanar/r/peer/bob/pose")
    c.feed(t + f"abc123 on {subject} is unauthorized to Reply (ingress) on coplanar/r/peer/bob/pose")
    assert c.snapshot() == {}
    for _ in range(3):
        c.feed_bytes((t + "Using cached result: abc123 is unauthorized to Put (ingress) on coplanar/r/peer/bob/pose")
                     .encode())
    assert c.feed_bytes((t + "Using cached result: abc123 is authorized to Put (ingress) on coplanar/r/peer/alice/pose")
                        .encode())
    assert c.snapshot() == {"alice": 3} and len(logged) == 1
    assert "put (ingress) on coplanar/r/peer/bob/pose" in logged[0]
    assert not c.feed("WARN zenoh_link_tls::unicast: something else")
    assert not c.feed_bytes(b"WARN zenoh_link_tls::unicast: something else")
    assert c.feed_bytes(b"TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor: Msg intercepted!")
    assert c.snapshot() == {"alice": 3}  # with the detail on, the drop line would count a denial twice
    plain = DenialCounter(period_s=60, emit=logged.append)
    plain.feed_bytes(b"TRACE rx-0 ThreadId(07) zenoh::net::routing::interceptor: Msg intercepted!")
    assert plain.snapshot() == {ANONYMOUS: 1} and "denied 1 message so far" in logged[-1]


def test_acl_rules_per_role():
    acl = acl_config(Roster("r", ("alice",), ("gpu1",), ("rec",), ("replay",)))
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert rules["alice-publish"]["key_exprs"] == ["coplanar/r/peer/alice/**", "coplanar/r/seats",
                                                   "coplanar/r/intersection"]
    assert "coplanar/r/alive/alice" in rules["alice-token"]["key_exprs"]
    assert not any("alive/*" in k or "alive/**" in k for k in rules["alice-token"]["key_exprs"])
    assert rules["gpu1-serve"]["key_exprs"] == ["coplanar/depth/**"]
    assert not any(r["id"].startswith("rec-") and set(r["messages"]) & {"put", "delete", "reply",
                                                                          "liveliness_token"} for r in acl["rules"])
    assert {s["id"]: (s["cert_common_names"], s["usernames"]) for s in acl["subjects"]}["alice"] == (["alice"],
                                                                                                     ["alice"])
    # The replayer speaks for the whole room (every peer's keys and tokens), never in the depth service.
    assert rules["replay-publish"]["key_exprs"] == ["coplanar/r/**", "coplanar/r/**/@adv/**"]
    assert "coplanar/r/alive/*" in rules["replay-token"]["key_exprs"]
    assert not any(k.startswith("coplanar/depth") for r in acl["rules"] if r["id"].startswith("replay-")
                   and r["id"] != "replay-read" for k in r["key_exprs"])


def test_router_needs_a_config_or_a_listen_endpoint():
    result = subprocess.run([sys.executable, "-m", "coplanar", "router"], cwd=ROOT, capture_output=True, text=True,
                            timeout=30)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "--config" in result.stderr


def test_a_plain_router_carries_plain_clients():
    (port,) = free_ports(1)
    router = subprocess.Popen([sys.executable, "-m", "coplanar", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sessions = []
    try:
        assert wait_listening(port)
        from coplanar.shared.net import make_config

        for _ in range(2):
            sessions.append(zenoh.open(make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                                   multicast=False)))
        got = []
        sessions[1].declare_subscriber("coplanar/plain/**", lambda s: got.append(s.payload.to_bytes()))
        assert wait_until(lambda: sessions[0].put("coplanar/plain/x", b"hi") or got, 5.0, 0.05)
    finally:
        for s in sessions:
            s.close()
        stop_processes([router])
