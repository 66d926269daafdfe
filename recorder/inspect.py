"""`coplanar inspect IN.mcap`: what each peer published, when, and what the leader decided.

One linear pass over the recording gives, per channel, the count, rate, longest gap and
size; per peer, its tracking state over time (from Pose and Status), the rejected-message
count it reported, and its pose latency (log time − publish time: network plus clock
offset, since both clocks are read on different machines); the leaders as announced by
Seats and Intersection, and the joins and leaves of liveliness tokens. `--plot` draws the
session from above (camera tracks, tables, shared areas in P') beside a timeline of states
and leaders; `--json` writes everything as one document.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coplanar.recorder.output import writing
from coplanar.shared.errors import UserError
from coplanar.shared.protocol import Hull, Intersection, Pose, ProtocolError, Seats, Status, decode_for_key
from coplanar.shared.recording import KIND_LIVELINESS, KIND_PUBLICATION, Recording, decode_map


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, metavar="IN.mcap", help="recording to inspect")
    parser.add_argument("--plot", type=Path, metavar="OUT.png", help="draw the session from above over time")
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="write the full report as JSON")


@dataclass
class _Channel:
    topic: str
    kind: str
    schema: str | None
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0
    max_gap_ns: int = 0
    undecodable: int = 0


@dataclass
class _Peer:
    states: list[tuple[float, str]] = field(default_factory=list)  # (t_rel, state) at each change
    last_state: str | None = None
    last_t: float = 0.0  # the peer's last message, where its last state ends
    latency_ms: list[float] = field(default_factory=list)
    track: list[tuple[float, float, float]] = field(default_factory=list)  # (t_rel, x, z)
    rejected: int = 0
    believed_leaders: list[tuple[float, str | None]] = field(default_factory=list)
    hulls: list[tuple[float, np.ndarray]] = field(default_factory=list)


def _state_change(peer: _Peer, t_rel: float, state: str) -> None:
    if state != peer.last_state:
        peer.states.append((t_rel, state))
        peer.last_state = state


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


@dataclass
class Session:
    """What the plot needs beyond the report: tracks, tables and shared areas."""

    peers: dict[str, _Peer]
    intersections: list[tuple[float, np.ndarray, float]]
    leaders: list[dict]
    duration: float


def analyse(recording: Recording) -> tuple[dict, Session]:
    """The inspection report of one recording, and the session for the plot (one pass)."""
    channels: dict[int, _Channel] = {}
    peers: dict[str, _Peer] = {}
    leaders: list[dict] = []
    liveliness: list[dict] = []
    intersections: list[tuple[float, np.ndarray, float]] = []
    t0: int | None = None
    t_last = 0

    def peer_of(name: str) -> _Peer:
        return peers.setdefault(name, _Peer())

    for msg in recording.messages():
        if t0 is None:
            t0 = msg.log_time_ns
        t_last = max(t_last, msg.log_time_ns)
        t_rel = (msg.log_time_ns - t0) / 1e9
        ch = channels.get(msg.channel.id)
        if ch is None:
            ch = channels[msg.channel.id] = _Channel(msg.topic, msg.kind, msg.channel.schema, first_ns=msg.log_time_ns,
                                                     last_ns=msg.log_time_ns)
        ch.max_gap_ns = max(ch.max_gap_ns, msg.log_time_ns - ch.last_ns)
        ch.last_ns = msg.log_time_ns
        ch.count += 1
        ch.bytes += len(msg.data)
        if msg.kind == KIND_LIVELINESS:
            m = decode_map(msg.data)
            if m is None:
                ch.undecodable += 1
            else:
                liveliness.append({"t": t_rel, "peer": m.get("peer"), "alive": bool(m.get("alive"))})
            continue
        if msg.kind != KIND_PUBLICATION:
            continue
        try:
            decoded = decode_for_key(msg.topic, msg.data)
        except ProtocolError:
            ch.undecodable += 1
            continue
        sender = getattr(decoded, "peer", None)
        if sender is not None:
            peer_of(sender).last_t = t_rel
        if isinstance(decoded, Pose):
            p = peer_of(decoded.peer)
            _state_change(p, t_rel, decoded.state)
            p.latency_ms.append((msg.log_time_ns - msg.publish_time_ns) / 1e6)
            if decoded.state == "ok":
                p.track.append((t_rel, decoded.p[0], decoded.p[2]))
        elif isinstance(decoded, Status):
            p = peer_of(decoded.peer)
            _state_change(p, t_rel, decoded.state)
            p.rejected = max(p.rejected, decoded.rejected)
            if not p.believed_leaders or p.believed_leaders[-1][1] != decoded.leader:
                p.believed_leaders.append((t_rel, decoded.leader))
        elif isinstance(decoded, Hull):
            peer_of(decoded.peer).hulls.append((t_rel, np.asarray(decoded.pts, dtype=float)))
        elif isinstance(decoded, (Seats, Intersection)):
            if not leaders or leaders[-1]["leader"] != decoded.leader:
                leaders.append({"t": t_rel, "leader": decoded.leader, "epoch": decoded.epoch})
            if isinstance(decoded, Intersection):
                intersections.append((t_rel, np.asarray(decoded.pts, dtype=float).reshape(-1, 2), decoded.area))

    duration = (t_last - t0) / 1e9 if t0 is not None else 0.0
    report = {
        "file": str(recording.path),
        "complete": recording.complete,
        "damage": recording.damage,
        "metadata": recording.metadata,
        "start_unix_s": None if t0 is None else t0 / 1e9,
        "duration_s": duration,
        "messages": sum(c.count for c in channels.values()),
        "channels": [
            {
                "topic": c.topic, "kind": c.kind, "schema": c.schema, "count": c.count, "bytes": c.bytes,
                "rate_hz": (c.count - 1) / ((c.last_ns - c.first_ns) / 1e9) if c.last_ns > c.first_ns else None,
                "max_gap_s": c.max_gap_ns / 1e9, "undecodable": c.undecodable,
            }
            for c in sorted(channels.values(), key=lambda c: c.topic)
        ],
        "peers": {
            name: {
                "states": [{"t": t, "state": s} for t, s in p.states],
                "time_in_state_s": _time_in_state(p.states, p.last_t),
                "rejected": p.rejected,
                "pose_latency_ms": {"p50": _pct(p.latency_ms, 50), "p99": _pct(p.latency_ms, 99),
                                    "count": len(p.latency_ms)},
                "believed_leader": [{"t": t, "leader": ld} for t, ld in p.believed_leaders],
                "hulls": len(p.hulls),
            }
            for name, p in sorted(peers.items())
        },
        "leaders": leaders,
        "leader_changes": max(0, len(leaders) - 1),
        "liveliness": liveliness,
        "intersections": [{"t": t, "area": area, "vertices": len(pts)} for t, pts, area in intersections],
    }
    return report, Session(peers, intersections, leaders, duration)


def _time_in_state(states: list[tuple[float, str]], last_t: float) -> dict[str, float]:
    out: dict[str, float] = {}
    for i, (t, s) in enumerate(states):
        end = states[i + 1][0] if i + 1 < len(states) else last_t
        out[s] = out.get(s, 0.0) + max(0.0, end - t)
    return out


def _print_report(r: dict) -> None:
    print(f"{r['file']}: {r['messages']} messages over {r['duration_s']:.1f} s"
          + ("" if r["complete"] else " (file not closed properly)"))
    meta = r["metadata"].get("coplanar")
    if meta:
        print(f"room {meta.get('room')!r}, protocol v{meta.get('protocol_version')}")
    print()
    print(f"{'channel':<46} {'kind':<12} {'count':>7} {'rate Hz':>8} {'max gap s':>9} {'KiB':>9} {'bad':>4}")
    for c in r["channels"]:
        rate = "-" if c["rate_hz"] is None else f"{c['rate_hz']:.1f}"
        print(f"{c['topic']:<46} {c['kind']:<12} {c['count']:>7} {rate:>8} {c['max_gap_s']:>9.3f} "
              f"{c['bytes'] / 1024:>9.1f} {c['undecodable']:>4}")
    if r["peers"]:
        print()
        print(f"{'peer':<20} {'latency p50 ms':>14} {'p99 ms':>8} {'rejected':>8}  states (s in each)")
        for name, p in r["peers"].items():
            lat = p["pose_latency_ms"]
            p50 = "-" if lat["p50"] is None else f"{lat['p50']:.2f}"
            p99 = "-" if lat["p99"] is None else f"{lat['p99']:.2f}"
            states = ", ".join(f"{s} {v:.1f}" for s, v in p["time_in_state_s"].items())
            changes = " -> ".join(s["state"] for s in p["states"])
            print(f"{name:<20} {p50:>14} {p99:>8} {p['rejected']:>8}  {states}  [{changes}]")
    print()
    print(f"leaders ({r['leader_changes']} changes): "
          + ", ".join(f"{ld['leader']} from {ld['t']:.2f} s" for ld in r["leaders"]) if r["leaders"] else
          "leaders: none announced (no Seats or Intersection recorded)")
    joins = sum(1 for e in r["liveliness"] if e["alive"])
    print(f"liveliness: {joins} joins, {len(r['liveliness']) - joins} leaves; "
          f"intersections: {len(r['intersections'])}")


STATE_COLOURS = {"ok": "tab:green", "init": "tab:orange", "lost": "tab:red"}


def _plot(session: Session, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    peers, intersections, leaders, duration = session.peers, session.intersections, session.leaders, session.duration
    names = sorted(peers)
    cmap = plt.get_cmap("tab10")
    colour = {n: cmap(i % 10) for i, n in enumerate(names)}
    fig, (top, timeline) = plt.subplots(1, 2, figsize=(14, 6), gridspec_kw={"width_ratios": [1.1, 1]})
    for n in names:
        p = peers[n]
        if p.track:
            tr = np.asarray(p.track)
            top.plot(tr[:, 1], tr[:, 2], "-", color=colour[n], lw=0.8, alpha=0.5)
            # Later positions are drawn more opaque so the direction of time reads from the track.
            alphas = 0.15 + 0.85 * (tr[:, 0] - tr[0, 0]) / max(1e-9, tr[-1, 0] - tr[0, 0])
            rgba = np.tile(np.asarray(colour[n]), (len(tr), 1))
            rgba[:, 3] = alphas
            top.scatter(tr[:, 1], tr[:, 2], s=6, c=rgba, label=f"{n} camera")
        for i, (_, pts) in enumerate(p.hulls):
            closed = np.vstack([pts, pts[:1]])
            last = i == len(p.hulls) - 1
            top.plot(closed[:, 0], closed[:, 1], "--" if last else ":", color=colour[n],
                     lw=1.5 if last else 0.7, label=f"{n} table" if last else None)
    for i, (_, pts, _) in enumerate(intersections):
        if len(pts) >= 3:
            last = i == len(intersections) - 1
            top.fill(pts[:, 0], pts[:, 1], color="black", alpha=0.25 if last else 0.04,
                     label="shared area (last)" if last else None)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x in P' (m)")
    top.set_ylabel("z in P' (m)")
    top.set_title("session from above (shared frame P')")
    top.legend(fontsize=7, loc="best")
    for row, n in enumerate(names):
        states = peers[n].states
        for i, (t, s) in enumerate(states):
            end = states[i + 1][0] if i + 1 < len(states) else peers[n].last_t
            timeline.barh(row, max(end - t, 1e-3), left=t, color=STATE_COLOURS.get(s, "grey"), height=0.6)
    for ld in leaders:
        timeline.axvline(ld["t"], color="black", lw=0.8, ls="--")
        timeline.text(ld["t"], len(names) - 0.4, f" {ld['leader']} leads", fontsize=7, rotation=90, va="top")
    timeline.set_yticks(range(len(names)), names)
    timeline.set_xlabel("time since the first message (s)")
    timeline.set_xlim(0, max(duration, 1e-3))
    timeline.set_title("tracking state (green ok, orange init, red lost) and leaders")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _check_plot_format(out: Path) -> None:
    """Before the pass over the recording: matplotlib picks the format from the suffix."""
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    if out.suffix.lower().lstrip(".") not in formats:
        raise UserError(f"--plot {out}: matplotlib cannot write {out.suffix or 'suffix-less'} pictures; "
                        "end the name in .png, .svg or .pdf")


def run(args: argparse.Namespace) -> int:
    # A table piped into `head` should end quietly, not with a BrokenPipeError traceback.
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if args.plot is not None:
        _check_plot_format(args.plot)
    recording = Recording(args.input)
    report, session = analyse(recording)
    _print_report(report)
    if report["damage"]:
        print(f"coplanar inspect: warning: {report['damage']}", file=sys.stderr)
    if args.plot is not None:
        with writing(args.plot, "plot"):
            _plot(session, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json is not None:
        with writing(args.json, "JSON report"):
            args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
