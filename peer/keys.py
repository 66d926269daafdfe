"""`coplanar keys`: a room's CA, certificates, passwords, router config with its ACL, and device configs.

See shared/security.py for what is generated and why; this module is the command line.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from coplanar.shared.security import DEFAULT_ROUTER_PORT, Roster, write_bundle


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("room", help="the room these keys are for (the ACL names its keys)")
    parser.add_argument("--peers", nargs="+", required=True, metavar="ID", help="the AR devices' peer ids")
    parser.add_argument("--workers", nargs="*", default=[], metavar="ID", help="depth workers' ids")
    parser.add_argument("--observers", nargs="*", default=[], metavar="ID",
                        help="read-only identities: a recorder, a viewer (subscribe and query, publish nothing)")
    parser.add_argument("--replayers", nargs="*", default=[], metavar="ID",
                        help="identities that may replay a recording into the room (coplanar replay): they speak "
                             "for every peer of it, so use them on a router of the replay's own, never on a device")
    parser.add_argument("--router-host", action="append", default=[], metavar="HOST",
                        help="a DNS name or IP address devices dial for the router (repeatable; the first is the "
                             "one written into the device configs; default localhost and 127.0.0.1)")
    parser.add_argument("--port", type=int, default=DEFAULT_ROUTER_PORT,
                        help=f"router port (default {DEFAULT_ROUTER_PORT})")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="link lease written into the device configs: a silently lost device is seen dead "
                             "within about this long (default: zenoh's, or the peer's --lease-ms)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write into (made 0700)")
    parser.add_argument("--new-ca", action="store_true",
                        help="replace the folder's CA and every identity (all devices need their new config)")


def run(args: argparse.Namespace) -> int:
    roster = Roster(room=args.room, peers=tuple(args.peers), workers=tuple(args.workers),
                    observers=tuple(args.observers), replayers=tuple(args.replayers))
    hosts = list(args.router_host) or ["localhost", "127.0.0.1"]
    bundle = write_bundle(args.out, roster, hosts=hosts, port=args.port, lease_ms=args.lease_ms, new_ca=args.new_ca)
    out = bundle.out
    print(f"room {roster.room}: {len(roster.peers)} peers, {len(roster.workers)} workers, "
          f"{len(roster.observers)} observers, {len(roster.replayers)} replayers; router tls/{hosts[0]}:{args.port} "
          f"(certificate for {', '.join(hosts)})")
    print(f"  router:  coplanar router --config {out / 'router.json5'}   (needs usrpwd.txt beside it)")
    for ident in roster.ids():
        print(f"  {roster.role(ident):8} {ident}: copy {out / (ident + '.json5')} to its machine, pass --config")
    print(f"  keep {out / 'ca.key'} offline: with it anyone can mint a device")
    return 0
