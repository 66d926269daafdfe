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

__version__ = "0.2.0"
