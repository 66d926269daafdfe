"""The import rules of docs/ARCHITECTURE.md, checked on the source (CI runs this with the suite).

Every module's imports are read with `ast` (nothing is imported, so a rule broken inside a
function body, where the lazy imports are, fails too). A rule names, per layer, the coplanar
modules it may import; the pure modules also have a short list of outside modules they may
use: no Zenoh, no threads, no clock, no files, so the live peer and `replay --offline` can
run them alike.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The namespace's folders (pyproject.toml's package-dir).
PACKAGES = {"coplanar": "coplanar", "coplanar.shared": "shared", "coplanar.peer": "peer",
            "coplanar.depth_worker": "depth_worker", "coplanar.recorder": "recorder", "coplanar.view": "view"}
OLD_TOP_LEVEL = {"shared", "peer", "depth_worker", "recorder", "view"}

# The tools: the `coplanar` command and what drives whole sessions. They may import anything;
# nothing in a package imports them.
TOOLS = ("coplanar.cli", "coplanar.__main__", "coplanar.demo", "coplanar.session_eval")
# The coordination core and what it is made of: pure (numpy and the pure shared modules only).
CORE = ("coplanar.peer.leader", "coplanar.peer.avatars", "coplanar.peer.coordination")
PURE_SHARED = ("coplanar.shared.geometry", "coplanar.shared.errors", "coplanar.shared.protocol")
# Outside modules a pure module may use: computation only (msgpack and re for the protocol's decoding).
PURE_OUTSIDE = {"__future__", "numpy", "math", "dataclasses", "collections", "itertools", "functools", "typing",
                "enum", "bisect", "msgpack", "re", "types"}

# Inside coplanar.shared, the modules that may touch the network or MCAP: the rest is files and numbers.
SHARED_IO = {"zenoh": ("coplanar.shared.net", "coplanar.shared.room_recorder"),
             "mcap": ("coplanar.shared.recording",)}

# (layer: a module or a package prefix, the coplanar prefixes it may import). The first layer that
# matches a module is its layer; a module may always import its own package's modules.
RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    *((m, ("coplanar",)) for m in TOOLS),
    ("coplanar.shared.geometry", ()),
    ("coplanar.shared.errors", ()),
    ("coplanar.shared.protocol", ("coplanar.shared.geometry", "coplanar.shared.errors")),
    # Everything shared with every process: never a device, worker, recorder or view module.
    ("coplanar.shared", ("coplanar.shared",)),
    ("coplanar.peer.leader", PURE_SHARED),
    ("coplanar.peer.avatars", PURE_SHARED),
    ("coplanar.peer.coordination", (*PURE_SHARED, "coplanar.peer.leader", "coplanar.peer.avatars")),
    # ORB-SLAM2's nouns: the shared modules only, never the process around them.
    ("coplanar.peer.slam", ("coplanar.shared", "coplanar.peer.slam")),
    # The device process may use the AR view's compositor and its live page (view/ar.py, view/web.py).
    ("coplanar.peer", ("coplanar.shared", "coplanar.peer", "coplanar.view.ar", "coplanar.view.web",
                       "coplanar.view.composer")),
    # The depth worker knows nothing of peers.
    ("coplanar.depth_worker", ("coplanar.shared", "coplanar.depth_worker")),
    # The recorder never imports the peer process: only the pure coordination core (replay --offline runs it).
    ("coplanar.recorder", ("coplanar.shared", "coplanar.recorder", *CORE)),
    # The views are subscribers like any other: the shared modules, the core, the peer's network
    # inbox and renderer, the recorder's Foxglove schemas and the worker's image header reader.
    ("coplanar.view", ("coplanar.shared", "coplanar.view", *CORE, "coplanar.peer.network", "coplanar.peer.render",
                       "coplanar.recorder.export", "coplanar.depth_worker.images", "coplanar.depth_worker")),
    # The namespace's own module holds the version and nothing else.
    ("coplanar", ()),
)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = [p for p in path.relative_to(ROOT / folder).with_suffix("").parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in the file, wherever it is (module level or in a function)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from coplanar.peer import leader` imports coplanar.peer.leader.
            if node.module.startswith("coplanar"):
                found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _layer(module: str) -> tuple[str, tuple[str, ...]]:
    for layer, allowed in RULES:
        if _under(module, layer):
            return layer, allowed
    raise AssertionError(f"{module} is in no layer of tests/test_layers.py RULES: add it (and to docs/ARCHITECTURE.md)")


MODULES = _modules()


def _is_module_or_package(name: str) -> bool:
    return name in MODULES


def broken_rules(modules: dict[str, Path]) -> list[str]:
    """Every import that breaks a rule, as `file:line: module imports X (why)`."""
    problems = []
    for module, path in sorted(modules.items()):
        where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        tool = module in TOOLS
        layer, allowed = _layer(module)
        pure = module in CORE or module in PURE_SHARED
        for line, name in _imports(path):
            top = name.split(".")[0]
            if top in OLD_TOP_LEVEL:
                problems.append(f"{where}:{line}: imports {name}: everything is under coplanar. (coplanar.{name})")
                continue
            if top != "coplanar":
                if pure and top not in PURE_OUTSIDE:
                    problems.append(f"{where}:{line}: {module} is pure but imports {name}")
                elif _under(module, "coplanar.shared") and top in SHARED_IO and module not in SHARED_IO[top]:
                    problems.append(f"{where}:{line}: {module} imports {top}: in shared only "
                                    f"{', '.join(SHARED_IO[top])} may")
                continue
            if not _is_module_or_package(name):
                continue  # `from coplanar.x import name`: the module itself is checked as its own entry
            if any(_under(name, t) for t in TOOLS) and not tool:
                problems.append(f"{where}:{line}: {module} imports the tool {name}: tools sit above every package")
                continue
            if tool or name == "coplanar" or _under(name, layer):
                continue
            if not any(_under(name, a) for a in allowed):
                problems.append(f"{where}:{line}: {module} (layer {layer}) may not import {name}")
    return problems


def test_every_module_keeps_the_import_rules():
    problems = broken_rules(MODULES)
    assert not problems, "import rules broken (docs/ARCHITECTURE.md):\n" + "\n".join(problems)


@pytest.mark.parametrize(("source", "why"), [
    ("from coplanar.peer.node import run\n", "may not import coplanar.peer.node"),
    ("def later():\n    import coplanar.peer.network as n\n", "may not import coplanar.peer.network"),
    ("from shared.geometry import inv_se3\n", "everything is under coplanar."),
    ("import zenoh\n", None),
])
def test_a_broken_rule_fails(tmp_path, source, why):
    """The check is real: a recorder module that imports the peer process, or the old top-level names, fails."""
    bad = tmp_path / "bad.py"
    bad.write_text(source)
    problems = broken_rules({"coplanar.recorder.bad": bad})
    if why is None:
        assert problems == []
    else:
        assert len(problems) == 1 and why in problems[0], problems


def test_only_the_network_and_recording_modules_of_shared_touch_zenoh_and_mcap(tmp_path):
    bad = tmp_path / "datasets.py"
    bad.write_text("import zenoh\nfrom mcap.writer import Writer\nimport cv2\n")
    problems = broken_rules({"coplanar.shared.datasets": bad})
    assert len(problems) == 2 and "imports zenoh" in problems[0] and "imports mcap" in problems[1], problems
    assert broken_rules({"coplanar.shared.net": bad}) == [problems[1].replace("coplanar.shared.datasets",
                                                                              "coplanar.shared.net")]


def test_the_pure_core_imports_no_zenoh_threads_or_clock(tmp_path):
    bad = tmp_path / "leader.py"
    bad.write_text("import numpy as np\nimport time\nimport zenoh\n")
    problems = broken_rules({"coplanar.peer.leader": bad})
    assert [p.split(": ", 1)[1] for p in problems] == [
        "coplanar.peer.leader is pure but imports time", "coplanar.peer.leader is pure but imports zenoh"]
