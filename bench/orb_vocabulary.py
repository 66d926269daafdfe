"""A DBoW2 vocabulary (ORBvoc.txt) for ORB-SLAM3, built from rooms the benchmarks never run on.

ORB-SLAM3 will not start without a bag-of-words vocabulary, and its own ORBvoc.txt is not
shipped with the `orbslam3-python` wheel. This script builds one the way DBoW2's
`TemplatedVocabulary::create` does, from frames of randomized rooms (`shared.sim.random_room`,
seeds 9000 and up: neither `bench_slam`'s preset rooms nor `bench_generalize`'s seeds):

- features: OpenCV ORB, 1000 a frame on an 8-level pyramid with scale factor 1.2 and a FAST
  threshold of 20 (ORB-SLAM's TUM settings; its own extractor spreads them over a grid,
  OpenCV's keeps the strongest, which only changes which corners are seen, not the
  descriptor);
- tree: hierarchical k-medians with k = 10 branches and at most L levels, seeded by
  k-means++ (probability ∝ Hamming distance, as DBoW2), centres by majority bits (a bit is
  set when at least half of the cluster has it, `FORB::meanValue`), a cluster of k or fewer
  descriptors split into one leaf each, a single descriptor a leaf;
- weights: TF-IDF, so each word stores its idf ln(N / Nᵢ) over the N training frames, Nᵢ of
  them holding the word after DBoW2's greedy descent (`setNodeWeights`); inner nodes 0;
- file: DBoW2's text format, read by `loadFromTextFile`: a header "k L scoring weighting"
  (0 0: L1 norm, TF-IDF, as ORBvoc.txt), then one line per node after the root: parent id,
  1 if a leaf (a word) else 0, the 32 descriptor bytes in decimal, the weight. Nodes are
  numbered breadth first, so a parent always comes before its children, which the loader
  needs. The last line has no newline: the loader reads until end of file and turns a final
  empty line into an extra node.

    .venv/bin/python bench/orb_vocabulary.py                  # build (or reuse) the cached one
    .venv/bin/python bench/orb_vocabulary.py --rooms 4 --frames-per-room 10 --levels 4 --out /tmp/voc.txt
    .venv/bin/python bench/orb_vocabulary.py --check FILE     # parse a vocabulary and print its shape
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".cache" / "coplanar" / "orbvoc"
DESCRIPTOR_BYTES = 32  # FORB::L
SCORING_L1 = 0
WEIGHTING_TF_IDF = 0
FIRST_SEED = 9000  # rooms of the vocabulary; the benchmarks use the presets and seeds below 4000
MAX_ITERATIONS = 30  # of k-medians at one node (DBoW2 runs to convergence; this bounds a rare cycle)


class VocabularyError(ValueError):
    """A vocabulary file that DBoW2's loader would refuse or misread."""


@dataclasses.dataclass
class Vocabulary:
    """A DBoW2 tree. Node 0 is the root (not in the file, no descriptor); `parent[0]` is -1."""
    k: int
    levels: int
    parent: np.ndarray      # (n,) int
    is_leaf: np.ndarray     # (n,) bool; the words, in node order
    descriptor: np.ndarray  # (n, 32) uint8
    weight: np.ndarray      # (n,) float; idf of a word, 0 for inner nodes
    scoring: int = SCORING_L1
    weighting: int = WEIGHTING_TF_IDF

    @property
    def n_nodes(self) -> int:
        return len(self.parent)

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def child_table(self) -> np.ndarray:
        """(n, widest) node ids of each node's children in file order, -1 padded."""
        kid = np.arange(1, self.n_nodes)
        order = np.argsort(self.parent[1:], kind="stable")
        par, kid = self.parent[1:][order], kid[order]
        first = np.searchsorted(par, par)  # index of each run's first child
        slot = np.arange(len(par)) - first
        table = np.full((self.n_nodes, int(slot.max()) + 1 if len(slot) else 1), -1, np.int64)
        table[par, slot] = kid
        return table

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """Node id of the word each descriptor falls into, by DBoW2's greedy descent
        (`transform`: at each node the nearest child, the first on a tie)."""
        table = self.child_table()
        d = np.asarray(descriptors, np.uint8).reshape(-1, DESCRIPTOR_BYTES)
        node = np.zeros(len(d), np.int64)
        for lo in range(0, len(d), 20000):  # in chunks: (m, width, 32) bytes per step
            part = node[lo:lo + 20000]
            active = ~self.is_leaf[part]
            while active.any():
                idx = np.flatnonzero(active)
                cand = table[part[idx]]
                dist = hamming_to(d[lo + idx], self.descriptor[np.maximum(cand, 0)])
                dist[cand < 0] = np.iinfo(np.int32).max
                part[idx] = cand[np.arange(len(idx)), np.argmin(dist, axis=1)]
                active = ~self.is_leaf[part]
        return node


def hamming_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances from each row of a (m, 32) to each of its candidates b (m, c, 32)."""
    return np.bitwise_count(a[:, None, :] ^ b).sum(axis=2, dtype=np.int32)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, n) Hamming distances between the rows of a (m, 32) and b (n, 32)."""
    return np.bitwise_count(a[:, None, :] ^ b[None, :, :]).sum(axis=2, dtype=np.int32)


def majority(d: np.ndarray) -> np.ndarray:
    """DBoW2's binary mean (`FORB::meanValue`): bit set when ≥ ceil(n/2) descriptors have it."""
    bits = np.unpackbits(d, axis=1)
    return np.packbits(bits.sum(axis=0) >= (len(d) + 1) // 2)


def orb_descriptors(image: np.ndarray, n_features: int = 1000) -> np.ndarray:
    """(n, 32) uint8 ORB descriptors of a BGR or grey image (see the module doc for the settings)."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, edgeThreshold=19, fastThreshold=20,
                         patchSize=31)
    _, desc = orb.detectAndCompute(grey, None)
    return np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if desc is None else desc


def kmedians(d: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Cluster labels (0..c-1, c ≤ k, no empty cluster) of binary descriptors d (n > k)."""
    n = len(d)
    centres = [int(rng.integers(n))]
    dmin = hamming(d, d[centres[0]][None])[:, 0].astype(float)
    while len(centres) < k:
        total = dmin.sum()
        if total <= 0:
            break  # every descriptor equals a centre already
        centres.append(int(rng.choice(n, p=dmin / total)))
        dmin = np.minimum(dmin, hamming(d, d[centres[-1]][None])[:, 0])
    c = d[centres]
    labels = np.argmin(hamming(d, c), axis=1)
    for _ in range(MAX_ITERATIONS):
        used = np.unique(labels)
        c = np.stack([majority(d[labels == j]) for j in used])
        new = np.argmin(hamming(d, c), axis=1)
        if np.array_equal(new, np.searchsorted(used, labels)):
            labels = new
            break
        labels = new
    return np.unique(labels, return_inverse=True)[1]


def build(per_image: list[np.ndarray], k: int = 10, levels: int = 6, seed: int = 0, log=None) -> Vocabulary:
    """The vocabulary tree of the descriptors of the training images, with TF-IDF weights."""
    if k < 2 or k > 20 or levels < 1 or levels > 10:
        raise VocabularyError(f"k must be 2..20 and L 1..10 (DBoW2's loader bounds), got k={k} L={levels}")
    per_image = [np.asarray(d, np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in per_image]
    data = np.concatenate(per_image) if per_image else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    if len(data) == 0:
        raise VocabularyError("no descriptors to build a vocabulary from")
    rng = np.random.default_rng(seed)
    parent, desc = [-1], [np.zeros(DESCRIPTOR_BYTES, np.uint8)]
    frontier = [(0, np.arange(len(data)))]  # (node, its descriptors): the nodes to split, level by level
    for level in range(1, levels + 1):
        t0, nxt = time.perf_counter(), []
        for node, idx in frontier:
            if len(idx) <= k:
                groups = [idx[j:j + 1] for j in range(len(idx))]
                centres = data[idx]
            else:
                labels = kmedians(data[idx], k, rng)
                groups = [idx[labels == j] for j in range(labels.max() + 1)]
                centres = np.stack([majority(data[g]) for g in groups])
            for g, c in zip(groups, centres, strict=True):
                parent.append(node)
                desc.append(c)
                if len(g) > 1:
                    nxt.append((len(parent) - 1, g))
        if log is not None:
            log(f"vocabulary: level {level}: {len(frontier)} nodes split, {len(parent)} nodes in all "
                f"({time.perf_counter() - t0:.0f} s)")
        frontier = nxt
    parent_a = np.asarray(parent, np.int64)
    is_leaf = np.ones(len(parent_a), bool)
    is_leaf[parent_a[1:]] = False
    voc = Vocabulary(k, levels, parent_a, is_leaf, np.stack(desc), np.zeros(len(parent_a)))
    # idf: ln(N / Ni), Ni the training images in which the word occurs (DBoW2's setNodeWeights).
    counts = np.zeros(voc.n_nodes, np.int64)
    words = voc.words(data)
    image = np.repeat(np.arange(len(per_image)), [len(d) for d in per_image])
    pairs = np.unique(np.stack([image, words], axis=1), axis=0)
    np.add.at(counts, pairs[:, 1], 1)
    hit = voc.is_leaf & (counts > 0)
    voc.weight[hit] = np.log(len(per_image) / counts[hit])
    return voc


def write_text(voc: Vocabulary, path: Path) -> None:
    """Write `voc` in DBoW2's text format (see the module doc), atomically."""
    lines = [f"{voc.k} {voc.levels} {voc.scoring} {voc.weighting}"]
    for i in range(1, voc.n_nodes):
        d = " ".join(map(str, voc.descriptor[i].tolist()))
        lines.append(f"{voc.parent[i]} {int(voc.is_leaf[i])} {d} {voc.weight[i]:.9g}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("\n".join(lines))
    tmp.replace(path)


def read_text(path: Path) -> Vocabulary:
    """Parse a DBoW2 text vocabulary, refusing what `loadFromTextFile` would refuse or misread."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise VocabularyError(f"vocabulary {path} cannot be read: {exc.strerror}") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()  # a final newline: DBoW2 adds a harmless empty leaf for it, we ignore it
    try:
        k, levels, scoring, weighting = (int(x) for x in lines[0].split())
    except (ValueError, IndexError):
        raise VocabularyError(f"vocabulary {path}: the first line is not 'k L scoring weighting'") from None
    if not (0 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(f"vocabulary {path}: header {k} {levels} {scoring} {weighting} is out of DBoW2's bounds")
    n = len(lines)  # the root plus one node per line
    parent = np.full(n, -1, np.int64)
    flag = np.zeros(n, bool)
    desc = np.zeros((n, DESCRIPTOR_BYTES), np.uint8)
    weight = np.zeros(n)
    for i, line in enumerate(lines[1:], start=1):
        f = line.split()
        if len(f) != DESCRIPTOR_BYTES + 3:
            raise VocabularyError(f"vocabulary {path}, node {i}: {len(f)} fields, not {DESCRIPTOR_BYTES + 3}")
        try:
            parent[i], leaf = int(f[0]), int(f[1])
            values = [int(x) for x in f[2:2 + DESCRIPTOR_BYTES]]
            weight[i] = float(f[-1])
        except ValueError:
            raise VocabularyError(f"vocabulary {path}, node {i}: a field is not a number") from None
        if not 0 <= parent[i] < i:
            raise VocabularyError(f"vocabulary {path}, node {i}: parent {parent[i]} does not come before it")
        if leaf not in (0, 1) or not all(0 <= v <= 255 for v in values):
            raise VocabularyError(f"vocabulary {path}, node {i}: leaf flag or descriptor byte out of range")
        flag[i] = leaf == 1
        desc[i] = values
    has_children = np.zeros(n, bool)
    has_children[parent[1:]] = True
    if np.any(flag & has_children) or np.any(~flag[1:] & ~has_children[1:]):
        raise VocabularyError(f"vocabulary {path}: a node's leaf flag disagrees with whether it has children")
    return Vocabulary(k, levels, parent, flag, desc, weight, scoring, weighting)


def training_frames(rooms: int, frames_per_room: int, first_seed: int = FIRST_SEED):
    """(seed, frame index, BGR image) spread evenly over each randomized room's path."""
    from coplanar.shared.sim import SequenceRenderer, random_room  # the project's renderer (not needed to read files)

    for seed in range(first_seed, first_seed + rooms):
        renderer = SequenceRenderer(random_room(seed, frames=300))
        for i in np.linspace(0, len(renderer.stamps) - 1, frames_per_room).round().astype(int):
            yield seed, int(i), renderer.render(int(i)).image


def cached(rooms: int = 12, frames_per_room: int = 25, k: int = 10, levels: int = 6, n_features: int = 1000,
           cache: Path = CACHE, log=print) -> Path:
    """The path of the vocabulary for these settings, built on first use."""
    from coplanar.shared.sim.sequence import RENDER_VERSION

    key = json.dumps({"rooms": rooms, "frames": frames_per_room, "k": k, "L": levels, "features": n_features,
                      "first_seed": FIRST_SEED, "render": RENDER_VERSION, "v": 1}, sort_keys=True)
    path = cache / f"ORBvoc-k{k}L{levels}-{hashlib.sha256(key.encode()).hexdigest()[:12]}.txt"
    if path.is_file():
        return path
    t0 = time.perf_counter()
    per_image = [orb_descriptors(img, n_features) for _, _, img in training_frames(rooms, frames_per_room)]
    n = sum(len(d) for d in per_image)
    log(f"vocabulary: {n} ORB descriptors from {len(per_image)} frames of {rooms} rooms "
        f"(seeds {FIRST_SEED}-{FIRST_SEED + rooms - 1}) in {time.perf_counter() - t0:.0f} s")
    t1 = time.perf_counter()
    voc = build(per_image, k, levels, log=log)
    write_text(voc, path)
    (path.with_suffix(".json")).write_text(json.dumps({**json.loads(key), "descriptors": n, "nodes": voc.n_nodes,
                                                        "words": voc.n_words}, indent=1))
    log(f"vocabulary: {voc.n_nodes} nodes, {voc.n_words} words, k={k} L={levels}, built in "
        f"{time.perf_counter() - t1:.0f} s -> {path}")
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rooms", type=int, default=12, help="randomized rooms to learn from (default 12)")
    ap.add_argument("--frames-per-room", type=int, default=25, help="frames of each room (default 25)")
    ap.add_argument("--k", type=int, default=10, help="branches per node (default 10)")
    ap.add_argument("--levels", type=int, default=6, help="levels L (default 6, as ORBvoc.txt)")
    ap.add_argument("--features", type=int, default=1000, help="ORB features per frame (default 1000)")
    ap.add_argument("--out", type=Path, help="write here instead of the cache")
    ap.add_argument("--check", type=Path, metavar="FILE", help="parse FILE and print its shape; build nothing")
    args = ap.parse_args()
    if args.check:
        try:
            voc = read_text(args.check)
        except VocabularyError as exc:
            print(exc, file=sys.stderr)
            return 1
        depth = np.zeros(voc.n_nodes, int)
        for i in range(1, voc.n_nodes):
            depth[i] = depth[voc.parent[i]] + 1
        print(f"{args.check}: k={voc.k} L={voc.levels} scoring={voc.scoring} weighting={voc.weighting}, "
              f"{voc.n_nodes - 1} nodes, {voc.n_words} words, deepest word at level {depth.max()}, "
              f"idf {voc.weight[voc.is_leaf].min():.3f}..{voc.weight[voc.is_leaf].max():.3f}")
        return 0
    sys.path.insert(0, str(ROOT))
    if args.out is None:
        print(cached(args.rooms, args.frames_per_room, args.k, args.levels, args.features))
        return 0
    per_image = [orb_descriptors(img, args.features) for _, _, img in training_frames(args.rooms, args.frames_per_room)]
    voc = build(per_image, args.k, args.levels)
    write_text(voc, args.out)
    print(f"{args.out}: {voc.n_nodes - 1} nodes, {voc.n_words} words from "
          f"{sum(len(d) for d in per_image)} descriptors of {len(per_image)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
