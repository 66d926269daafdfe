"""The shared Zenoh flags and the `coplanar` entry point."""

import argparse
import json
import subprocess
import sys
import time

import pytest

from coplanar import cli
from coplanar.shared import net
from coplanar.shared.errors import UserError


def _args(*argv):
    p = argparse.ArgumentParser()
    net.add_zenoh_arguments(p)
    return p.parse_args(list(argv))


def test_flags_become_config():
    conf = net.config_from_args(_args("--listen", "tcp/127.0.0.1:7999", "--connect", "tcp/127.0.0.1:7998",
                                      "--no-multicast", "--lease-ms", "1500"))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1500
    assert json.loads(conf.get_json("mode")) == "peer"


def test_missing_and_broken_config_files_are_one_sentence(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        net.config_from_args(_args("--config", str(tmp_path / "nope.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(UserError, match="not valid"):
        net.config_from_args(_args("--config", str(bad)))


def test_config_file_is_kept_unless_a_flag_overrides_it(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7000"] }, '
                 'transport: { link: { tx: { lease: 9000 } } } }')
    conf = net.config_from_args(_args("--config", str(f)))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 9000
    conf = net.config_from_args(_args("--config", str(f), "--zenoh-mode", "peer", "--lease-ms", "2000"))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000


def test_defaults_without_a_file():
    conf = net.config_from_args(_args())
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == net.DEFAULT_LEASE_MS
    assert json.loads(conf.get_json("timestamping/enabled")) is True


def test_two_loopback_sessions_talk():
    a, b = net.free_port(), net.free_port()
    s1 = net.open_session(net.loopback_config(a))
    s2 = net.open_session(net.loopback_config(b, [a]))
    try:
        got = []
        sub = s2.declare_subscriber("coplanar/test/x", lambda s: got.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            s1.put("coplanar/test/x", b"hello")
            time.sleep(0.05)
        sub.undeclare()
        assert got and got[0] == b"hello"
    finally:
        s1.close()
        s2.close()


def test_every_registered_command_answers_help():
    out = subprocess.run([sys.executable, "-m", "coplanar",
                          "--help"], capture_output=True, text=True, check=True).stdout
    for name, _, _ in cli.COMMANDS:
        assert name in out
        sub = subprocess.run([sys.executable, "-m", "coplanar", name, "--help"], capture_output=True, text=True)
        assert sub.returncode == 0, f"coplanar {name} --help failed: {sub.stderr[-500:]}"
        assert "usage: coplanar " + name in sub.stdout


def test_unknown_command_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "coplanar", "teleport"], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice" in r.stderr
