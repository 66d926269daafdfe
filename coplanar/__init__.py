"""coplanar: multi-user AR positioning on a shared virtual table (monocular SLAM, Zenoh peers, MCAP logs).

Everything lives under this one namespace; the subpackages sit at the top of the repository
(pyproject.toml maps them):

- `coplanar.shared`: geometry, wire protocol, datasets, metrics, recording, networking, synthetic rooms;
- `coplanar.peer`: the AR device process (SLAM, marker scale, table, coordination, AR view);
- `coplanar.depth_worker`: the depth queryable (ONNX Runtime);
- `coplanar.recorder`: MCAP recording, replay, inspection, Foxglove export;
- `coplanar.view`: the live browser dashboard and Foxglove server;
- this package itself: the `coplanar` command and the tools that drive whole sessions (demo, session scoring).

docs/ARCHITECTURE.md says which may import which.
"""

import os as _os

# In a source tree the subpackages are its folders beside this one (pyproject.toml's package-dir).
# An editable install maps `coplanar.peer` & co. to the checkout it was made from, whichever
# tree `coplanar` itself came from: with another checkout first on the path (a bench's baseline
# revision, a second clone) its own `coplanar/` was imported with the installed checkout's peer/
# and shared/, silently. Resolving them beside this file first keeps one tree's code together.
_tree = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if all(_os.path.isfile(_os.path.join(_tree, *f)) for f in (("pyproject.toml",), ("peer", "__init__.py"))):
    __path__.append(_tree)

__version__ = "0.2.0"

# numpy's OpenBLAS starts a thread per core, and between calls its idle threads spin: a
# ground-truth peer at 30 Hz on this 2-core box spent 13.0 s of CPU in 12 s, and 5.5 s with one
# BLAS thread. Our products and solves are 3×3 to about 100×100 (point clouds times a rotation,
# local BA), where more threads buy nothing: `coplanar track` took the same time either way.
# It must be set before numpy is first imported, which `coplanar …` and `python -m coplanar` do
# after this; a value the user set wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
