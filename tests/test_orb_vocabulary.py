"""bench/orb_vocabulary.py: a DBoW2 tree from real ORB descriptors of rendered frames, written
in DBoW2's text format and read back (no ORB-SLAM3 needed)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from orb_vocabulary import (  # noqa: E402
    DESCRIPTOR_BYTES,
    FIRST_SEED,
    VocabularyError,
    build,
    hamming,
    orb_descriptors,
    read_text,
    write_text,
)

from coplanar.shared.sim import SequenceRenderer, random_room  # noqa: E402


@pytest.fixture(scope="module")
def per_image() -> list[np.ndarray]:
    renderer = SequenceRenderer(random_room(FIRST_SEED, frames=30))
    return [orb_descriptors(renderer.render(i).image, 300) for i in (0, 14, 29)]


def depth_of(parent: np.ndarray) -> np.ndarray:
    depth = np.zeros(len(parent), int)
    for i in range(1, len(parent)):
        depth[i] = depth[parent[i]] + 1
    return depth


def test_tree_round_trips_through_dbow2_text(per_image, tmp_path):
    assert all(len(d) > 150 and d.shape[1] == DESCRIPTOR_BYTES for d in per_image)
    voc = build(per_image, k=5, levels=3)
    path = tmp_path / "voc.txt"
    write_text(voc, path)
    text = path.read_text()
    lines = text.split("\n")
    assert lines[0].split() == ["5", "3", "0", "0"]          # k L scoring(L1) weighting(TF-IDF)
    assert not text.endswith("\n")                          # DBoW2's loader would add a node for it
    assert all(len(line.split()) == 3 + DESCRIPTOR_BYTES for line in lines[1:])

    back = read_text(path)
    assert back.n_nodes == voc.n_nodes == len(lines)        # the root is not in the file
    np.testing.assert_array_equal(back.parent, voc.parent)
    np.testing.assert_array_equal(back.is_leaf, voc.is_leaf)
    np.testing.assert_array_equal(back.descriptor[1:], voc.descriptor[1:])
    np.testing.assert_allclose(back.weight, voc.weight, rtol=1e-8)

    # A leaf is exactly a node without children; no node has more than k; no word below level L.
    n_children = np.bincount(back.parent[1:], minlength=back.n_nodes)
    np.testing.assert_array_equal(back.is_leaf[1:], n_children[1:] == 0)
    assert n_children.max() <= 5 and n_children[0] >= 2
    assert depth_of(back.parent).max() <= 3
    assert np.all(np.diff(depth_of(back.parent)) >= 0)      # breadth first: parents before children

    # Weights: 0 on inner nodes; each word's idf is ln(N / Ni) over the 3 training frames.
    assert np.all(back.weight[~back.is_leaf] == 0)
    counts = np.zeros(back.n_nodes, int)
    for d in per_image:
        words = back.words(d)
        assert back.is_leaf[words].all()
        counts[np.unique(words)] += 1
    hit = back.is_leaf & (counts > 0)
    np.testing.assert_allclose(back.weight[hit], np.log(3 / counts[hit]), rtol=1e-8)
    assert hit.sum() > 0.9 * back.n_words                   # nearly every word is met by its own data
    assert back.weight[hit].max() == pytest.approx(np.log(3))


def test_hamming_counts_differing_bits(per_image):
    a, b = per_image[0][:7], per_image[1][:5]
    bits = np.unpackbits(a, axis=1)[:, None, :] != np.unpackbits(b, axis=1)[None, :, :]
    np.testing.assert_array_equal(hamming(a, b), bits.sum(axis=2))


def test_reader_refuses_what_dbow2_would_misread(per_image, tmp_path):
    voc = build(per_image[:1], k=10, levels=2)
    path = tmp_path / "voc.txt"
    write_text(voc, path)
    lines = path.read_text().split("\n")
    bad = tmp_path / "bad.txt"

    def refuses(changed: list[str], match: str) -> None:
        bad.write_text("\n".join(changed))
        with pytest.raises(VocabularyError, match=match):
            read_text(bad)

    node1 = lines[1].split()
    refuses([lines[0], " ".join(["5", *node1[1:]]), *lines[2:]], "parent")      # a parent after its child
    refuses([lines[0], " ".join(node1[:-5]), *lines[2:]], "fields")             # a truncated node
    refuses(["10 11 0 0", *lines[1:]], "bounds")                                # L above DBoW2's 10
    refuses([lines[0], " ".join([node1[0], "1", *node1[2:]]), *lines[2:]], "leaf flag")  # a word with children
