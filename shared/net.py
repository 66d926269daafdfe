"""The Zenoh flags every coplanar process accepts, turned into a `zenoh.Config`.

One place so that a peer, a depth worker, a recorder and a replayer all connect the
same way: peer mode with multicast scouting by default (peers on one LAN find each
other with no flags), `--connect tcp/host:7447` to meet through a router across
buildings, `--listen` to accept direct connections, `--config` for anything else.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
from pathlib import Path

import zenoh

from coplanar.shared.errors import UserError
from coplanar.shared.procs import wait_until

# A SIGKILLed peer's sockets close at once, but a silent loss (Wi-Fi, power) is only
# noticed when the link lease runs out; 10 s by default is too slow for leader takeover.
DEFAULT_LEASE_MS = 3000
CONFIG_FILE_META = "coplanar_config_file"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    # --zenoh-mode, not --mode: the peer's --mode is the paper's classroom/collaboration mode.
    g.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                   help="zenoh session mode (default: peer, or what --config says)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", type=Path, metavar="FILE",
                   help="zenoh json5 configuration file; the flags above override it")
    g.add_argument("--no-multicast", action="store_true",
                   help="disable multicast scouting (use with --connect/--listen)")
    g.add_argument("--lease-ms", type=int, default=None,
                   help=f"link lease: how fast a silently lost peer is noticed (default {DEFAULT_LEASE_MS}, "
                        "or what --config says)")


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(
        mode=getattr(args, "zenoh_mode", None),
        connect=getattr(args, "connect", []) or [],
        listen=getattr(args, "listen", []) or [],
        config_file=getattr(args, "config", None),
        multicast=not getattr(args, "no_multicast", False),
        lease_ms=getattr(args, "lease_ms", None),
    )


def make_config(
    *,
    mode: str | None = None,
    connect: list[str] | tuple[str, ...] = (),
    listen: list[str] | tuple[str, ...] = (),
    config_file: Path | None = None,
    multicast: bool = True,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """Flags over the config file over coplanar's defaults (peer mode, 3 s lease, timestamps on).

    `mode` and `lease_ms` left as None keep what the file says, or the defaults without a file.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise UserError(f"zenoh config file {path} does not exist; pass an existing json5 file to --config")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error type with the parser message
            raise UserError(f"zenoh config file {path} is not valid json5 zenoh config ({exc}); fix the file") from exc
        if json.loads(conf.get_json("metadata")) is None:
            # open_session names the file when the link is refused; a zenoh.Config holds no other attribute.
            conf.insert_json5("metadata", json.dumps({CONFIG_FILE_META: str(path)}))
    else:
        conf = zenoh.Config()
    if mode is None and config_file is None:
        mode = "peer"
    if lease_ms is None and config_file is None:
        lease_ms = DEFAULT_LEASE_MS
    settings: list[tuple[str, str, str]] = [
        # zenoh.ext advanced publishers (history for late joiners) refuse to start without timestamps.
        ("timestamping/enabled", "true", "timestamping"),
    ]
    if mode is not None:
        settings.append(("mode", json.dumps(mode), "--mode"))
    if connect:
        settings.append(("connect/endpoints", json.dumps(list(connect)), "--connect"))
    if listen:
        settings.append(("listen/endpoints", json.dumps(list(listen)), "--listen"))
    if not multicast:
        settings.append(("scouting/multicast/enabled", "false", "--no-multicast"))
    if lease_ms is not None:
        settings.append(("transport/link/tx/lease", str(int(lease_ms)), "--lease-ms"))
    for path, value, flag in settings:
        try:
            conf.insert_json5(path, value)
        except Exception as exc:
            raise UserError(f"zenoh rejected {flag} {value} ({exc}); fix that flag or the config file") from exc
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise UserError(_open_failure(conf, exc)) from None


def _open_failure(conf: zenoh.Config, exc: Exception) -> str:
    """One sentence for a session that did not open; for a client of a router, naming the config and the causes."""
    # zenoh appends the Rust source location ("at /root/.cargo/…/orchestrator.rs:388."): noise to a user.
    exc = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()
    meta = json.loads(conf.get_json("metadata")) or {}
    source = meta.get(CONFIG_FILE_META) if isinstance(meta, dict) else None
    mode = json.loads(conf.get_json("mode"))
    if mode == "client":
        endpoints = json.loads(conf.get_json("connect/endpoints"))
        if isinstance(endpoints, dict):
            endpoints = endpoints.get("client", [])
        tls = json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) is not None or \
            json.loads(conf.get_json("transport/link/tls/root_ca_certificate_base64")) is not None
        where = f"the router at {', '.join(endpoints) or '(no --connect endpoint)'}"
        how = f"with {source}" if source else "with the --connect flags"
        cause = ("the router refused the link or is not running: check that it runs, and that this config's "
                 "certificate, CA and password come from the router's coplanar keys folder"
                 if tls else "check that the router runs and the endpoint is right")
        return f"could not connect to {where} {how} ({exc}): {cause}"
    return (f"could not open a zenoh session{' with ' + source if source else ''} ({exc}); check the "
            "--listen/--connect endpoints and that ports are free")


def loopback_config(port: int, connect_ports: list[int] | tuple[int, ...] = ()) -> zenoh.Config:
    """Config for tests and local demos: listen on 127.0.0.1:port, connect to others, no multicast."""
    return make_config(
        listen=[f"tcp/127.0.0.1:{port}"],
        connect=[f"tcp/127.0.0.1:{p}" for p in connect_ports],
        multicast=False,
    )


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_ports(n: int) -> list[int]:
    """n distinct free loopback ports (free_port alone may hand out the same port twice)."""
    ports: list[int] = []
    while len(ports) < n:
        port = free_port()
        if port not in ports:
            ports.append(port)
    return ports


def wait_listening(port: int, timeout: float = 20.0) -> bool:
    """True once something accepts TCP connections on 127.0.0.1:port, False after `timeout` s."""
    def accepts() -> bool:
        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", port)) == 0

    return wait_until(accepts, timeout, 0.05)
