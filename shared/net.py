"""The Zenoh flags every coplanar process accepts, turned into a `zenoh.Config`.

One place so that a peer, a depth worker, a recorder and a replayer all connect the
same way: peer mode with multicast scouting by default (peers on one LAN find each
other with no flags), `--connect tcp/host:7447` to meet through a router across
buildings, `--listen` to accept direct connections, `--config` for anything else.
"""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path

import zenoh

from shared.errors import UserError

# A SIGKILLed peer's sockets close at once, but a silent loss (Wi-Fi, power) is only
# noticed when the link lease runs out; 10 s by default is too slow for leader takeover.
DEFAULT_LEASE_MS = 3000


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="zenoh session mode (default: peer)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", type=Path, metavar="FILE",
                   help="zenoh json5 configuration file; the flags above override it")
    g.add_argument("--no-multicast", action="store_true",
                   help="disable multicast scouting (use with --connect/--listen)")
    g.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                   help=f"link lease: how fast a silently lost peer is noticed (default {DEFAULT_LEASE_MS})")


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(
        mode=getattr(args, "mode", "peer"),
        connect=getattr(args, "connect", []) or [],
        listen=getattr(args, "listen", []) or [],
        config_file=getattr(args, "config", None),
        multicast=not getattr(args, "no_multicast", False),
        lease_ms=getattr(args, "lease_ms", DEFAULT_LEASE_MS),
    )


def make_config(
    *,
    mode: str = "peer",
    connect: list[str] | tuple[str, ...] = (),
    listen: list[str] | tuple[str, ...] = (),
    config_file: Path | None = None,
    multicast: bool = True,
    lease_ms: int = DEFAULT_LEASE_MS,
) -> zenoh.Config:
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise UserError(f"zenoh config file {path} does not exist; pass an existing json5 file to --config")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error type with the parser message
            raise UserError(f"zenoh config file {path} is not valid json5 zenoh config ({exc}); fix the file") from exc
    else:
        conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(mode))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if not multicast:
            conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    except Exception as exc:
        raise UserError(f"zenoh rejected the connection flags ({exc}); check --connect/--listen endpoints") from exc
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise UserError(
            f"could not open a zenoh session ({exc}); check the --listen/--connect endpoints and that ports are free"
        ) from exc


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
