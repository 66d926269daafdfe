"""The wheel a user installs, installed outside the repository and run from a folder with no checkout.

The wheel is built from this checkout (pip, with setuptools from the registry as pyproject.toml
asks), installed into a fresh virtual environment in a temporary folder and run from another
one, so nothing can come from the source tree: `coplanar --version`, a rendered room, a
two-peer ground-truth session on loopback and a depth query against the bundled test model.
The environment borrows the test environment's third-party packages (a `.pth` line; pip is
told to use no index, so the wheel's declared dependencies must all resolve from them) instead
of downloading OpenCV, ONNX Runtime and Zenoh again on every run.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import textwrap
import venv
import zipfile
from pathlib import Path

import pytest

from coplanar.shared.net import free_ports

ROOT = Path(__file__).resolve().parents[1]
BIN = "Scripts" if os.name == "nt" else "bin"
ROOM = "wheel"
PACKAGE_FOLDERS = ("coplanar", "shared", "peer", "depth_worker", "recorder", "view")


def _run(cmd: list[str], cwd: Path, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, **kw)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
    return res


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the fresh venv's python, its `coplanar`, a working folder with no checkout, the wheel)."""
    base = tmp_path_factory.mktemp("wheel")
    # Built from a copy of what the wheel is made of: pip builds in the source tree, and its build/
    # must not land in the checkout (nor race a concurrent build there).
    src = base / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for folder in PACKAGE_FOLDERS:
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    dist = base / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)], cwd=base, timeout=600)
    wheel = next(dist.glob("coplanar-*.whl"))
    env_dir = base / "env"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / BIN / "python"
    where = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    purelib = _run([str(py), "-c", where], cwd=base).stdout.strip()
    # Appended after the environment's own site-packages: the wheel installed there wins over anything borrowed.
    Path(purelib, "borrowed-test-deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    _run([str(py), "-m", "pip", "install", "-q", "--no-index", str(wheel)], cwd=base, timeout=300)
    work = base / "work"
    work.mkdir()
    return py, env_dir / BIN / "coplanar", work, wheel


def test_the_wheel_holds_one_namespace_and_its_data(installed):
    *_, wheel = installed
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"coplanar"}, tops
    # Complete package data: every file the code reads at run time (the test model, the Foxglove
    # schemas, the live views' pages) and every module of the source tree.
    wanted = [f"coplanar/depth_worker/models/{p.name}" for p in (ROOT / "depth_worker/models").glob("*.onnx")]
    schemas = ROOT / "recorder/foxglove_schemas"
    wanted += [f"coplanar/recorder/foxglove_schemas/{p.name}" for p in schemas.glob("*.json")]
    wanted += [f"coplanar/view/static/{p.name}" for p in (ROOT / "view/static").iterdir()]
    for folder in PACKAGE_FOLDERS:
        prefix = "coplanar" if folder == "coplanar" else f"coplanar/{folder}"
        wanted += [f"{prefix}/{p.relative_to(ROOT / folder).as_posix()}" for p in (ROOT / folder).rglob("*.py")]
    assert len(wanted) > 50  # the globs found the tree
    missing = sorted(set(wanted) - set(names))
    assert not missing, missing


def test_installed_outside_the_checkout_it_runs_and_the_old_names_are_gone(installed):
    py, coplanar, work, _ = installed
    from coplanar import __version__

    assert _run([str(coplanar), "--version"], cwd=work).stdout.strip() == f"coplanar {__version__}"
    where = _run([str(py), "-c", "import coplanar.shared.geometry as g; print(g.__file__)"], cwd=work).stdout
    assert str(ROOT) not in where and "site-packages" in where
    for old in ("shared", "peer", "depth_worker", "recorder", "view"):
        res = subprocess.run([str(py), "-c", f"import {old}"], cwd=work, capture_output=True, text=True, timeout=60)
        assert res.returncode != 0 and "ModuleNotFoundError" in res.stderr, (old, res.stderr)


def test_installed_a_room_two_peers_and_a_depth_query(installed):
    py, coplanar, work, _ = installed
    room = work / "room-a"
    _run([str(coplanar), "sim", "room-a", str(room), "--frames", "5"], cwd=work)
    assert (room / "groundtruth.txt").is_file() and (room / "camera.yaml").is_file()

    ports = free_ports(4)
    common = ["--no-multicast", "--room", ROOM]
    worker = subprocess.Popen([str(coplanar), "depth-worker", "--device", "cpu", "--threads", "1",
                               "--status-every", "0", "--no-multicast", "--listen", f"tcp/127.0.0.1:{ports[2]}"],
                              cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peers = {}
    try:
        for i, name in enumerate(("alice", "bob")):
            connect = ["--connect", f"tcp/127.0.0.1:{ports[0]}"] if i else []
            peers[name] = subprocess.Popen(
                [str(coplanar), "peer", "--id", name, "--source", str(room), "--tracker", "groundtruth", *common,
                 "--realtime", "--loop", "--duration", "6", "--listen", f"tcp/127.0.0.1:{ports[i]}", *connect,
                 "--stats-json", str(work / f"{name}.json")],
                cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for name, proc in peers.items():
            _, err = proc.communicate(timeout=180)
            assert proc.returncode == 0, f"{name}: {err}"
        for name, other in (("alice", "bob"), ("bob", "alice")):
            net = json.loads((work / f"{name}.json").read_text())["network"]
            events = net["events"]
            assert any(e["kind"] == "alive" and e["peer"] == other for e in events), f"{name} never saw {other}"
            assert net["latency_ms"].get(other), f"{name} got no pose of {other}"
            # The smaller id led while both were live (the one left at the end leads itself).
            assert any(e["kind"] == "leader" and e["leader"] == "alice" for e in events) or name == "alice"
            assert any(e["kind"] == "intersection" and sorted(e["members"]) == ["alice", "bob"] for e in events)
        # A depth query from the installed package against the worker serving its bundled test model.
        probe = textwrap.dedent(f"""
            import time, cv2, numpy as np
            from coplanar.depth_worker.testmodel import TEST_MODEL_NAME, ramp_image
            from coplanar.shared.net import loopback_config, open_session
            from coplanar.shared.protocol import DepthReply, DepthRequest, decode_depth_reply, key_depth
            session = open_session(loopback_config({ports[3]}, [{ports[2]}]))
            png = cv2.imencode(".png", ramp_image())[1].tobytes()
            payload = DepthRequest("probe", 1, time.time(), "png", png).encode()
            deadline = time.time() + 60
            while time.time() < deadline:
                for reply in session.get(key_depth(TEST_MODEL_NAME), payload=payload, timeout=5.0):
                    if reply.ok is not None:
                        ans = decode_depth_reply(reply.ok.payload.to_bytes())
                        assert isinstance(ans, DepthReply), ans
                        print(ans.model, ans.w, ans.h, ans.kind)
                        raise SystemExit(0)
                time.sleep(0.5)
            raise SystemExit("no depth reply in 60 s")
        """)
        out = _run([str(py), "-c", probe], cwd=work, timeout=120).stdout.split()
        from coplanar.depth_worker.testmodel import TEST_MODEL_NAME

        assert out == [TEST_MODEL_NAME, "640", "480", "inverse_relative"], out
    finally:
        for proc in [worker, *peers.values()]:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=20)
