"""File sources decode frames ahead on a thread (shared/datasets.py Prefetch): order, bound, close, errors."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from coplanar.shared.datasets import PREFETCH_FRAMES, Intrinsics, Prefetch, SourceFrame, open_source, write_camera_yaml
from coplanar.shared.errors import UserError

N = 8


def _tum(root: Path, n: int = N) -> Path:
    """A small TUM folder of real PNGs: frame k's colour is k everywhere, its depth k+1 mm·5."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth = [], []
    for k in range(n):
        t = 100.0 + k / 30
        img = np.full((24, 32, 3), (k * 20, 255 - k * 20, k), np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), img)
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((24, 32), 5 * (k + 1), np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    write_camera_yaml(root / "camera.yaml", Intrinsics(30.0, 30.0, 16.0, 12.0, (0.0,) * 5, 32, 24, 30.0))
    return root


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("prefetch ")]


def _no_prefetch_threads(timeout: float = 2.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not _prefetch_threads():
            return True
        time.sleep(0.01)
    return False


def test_frames_come_in_order_and_equal_to_reading_the_files(tmp_path):
    root = _tum(tmp_path / "tum")
    with open_source(root) as src:
        names = [line.split()[1] for line in (root / "rgb.txt").read_text().splitlines()]
        frames = list(src)
        assert [f.index for f in frames] == list(range(N))
        assert [f.t for f in frames] == sorted(f.t for f in frames)
        for f, name in zip(frames, names, strict=True):
            assert np.array_equal(f.image, cv2.imread(str(root / name), cv2.IMREAD_COLOR))
            assert f.depth is not None and np.allclose(f.depth, 5 * (f.index + 1) / 5000.0)
        # A second pass (--loop) gives the same frames again, from a thread of its own.
        again = list(src)
        assert [f.index for f in again] == list(range(N))
        assert all(np.array_equal(a.image, b.image) for a, b in zip(frames, again, strict=True))
    assert _no_prefetch_threads()


def test_an_image_folder_is_prefetched_too(tmp_path):
    root = _tum(tmp_path / "tum")
    (root / "rgb" / "camera.yaml").write_text((root / "camera.yaml").read_text())
    with open_source(root / "rgb") as src:
        assert [int(f.image[0, 0, 2]) for f in src] == list(range(N))
    assert _no_prefetch_threads()


def test_never_more_than_a_few_frames_ahead(tmp_path):
    root = _tum(tmp_path / "tum")
    files = sorted((root / "rgb").glob("*.png"))
    decoded = []

    def decode():
        for k, p in enumerate(files):
            decoded.append(k)
            yield SourceFrame(k, float(k), cv2.imread(str(p)))

    ahead = Prefetch(decode, "bound")
    it = iter(ahead)
    first = next(it)
    time.sleep(0.3)  # the consumer is slow: the decoder must wait for it
    # The queue holds PREFETCH_FRAMES; one more may be decoded, waiting for room.
    assert first.index == 0 and len(decoded) <= 1 + PREFETCH_FRAMES + 1
    assert [f.index for f in it] == list(range(1, len(files)))
    assert _no_prefetch_threads()


def test_close_stops_the_thread_of_a_source_left_half_read(tmp_path):
    root = _tum(tmp_path / "tum")
    src = open_source(root)
    it = iter(src)
    assert next(it).index == 0
    assert _prefetch_threads()
    src.close()
    assert _no_prefetch_threads(1.0)
    # Breaking out of a loop stops it too, without a close().
    src2 = open_source(root)
    for f in src2:
        if f.index == 2:
            break
    assert _no_prefetch_threads(1.0)


@pytest.mark.parametrize("damage", ["missing", "broken"])
def test_a_bad_image_is_one_sentence_after_the_frames_before_it(tmp_path, damage):
    root = _tum(tmp_path / "tum")
    bad = sorted((root / "rgb").glob("*.png"))[3]
    if damage == "missing":
        bad.unlink()
    else:
        bad.write_bytes(b"not a png at all")
    got = []
    with open_source(root) as src, pytest.raises(UserError) as err:
        for f in src:
            got.append(f.index)
    assert got == [0, 1, 2]
    assert str(err.value) == f"image {bad} is missing or not a readable image; re-export or remove it"
    assert _no_prefetch_threads()


def test_an_8_bit_depth_image_is_still_its_sentence(tmp_path):
    root = _tum(tmp_path / "tum")
    bad = sorted((root / "depth").glob("*.png"))[1]
    cv2.imwrite(str(bad), np.zeros((24, 32), np.uint8))
    with open_source(root) as src, pytest.raises(UserError, match=r"is a 8-bit PNG, but TUM depth is 16-bit"):
        list(src)
    assert _no_prefetch_threads()


def test_deferred_colour_is_decoded_when_read_and_its_errors_are_the_same_sentence(tmp_path):
    root = _tum(tmp_path / "tum")
    files = sorted((root / "rgb").glob("*.png"))
    with open_source(root, deferred_image=True) as src:
        frames = list(src)
    assert [f.index for f in frames] == list(range(N))
    assert all(f.depth is not None for f in frames)
    assert all(f._image is None for f in frames)  # nothing decoded yet
    assert np.array_equal(frames[5].image, cv2.imread(str(files[5]), cv2.IMREAD_COLOR))
    files[2].write_bytes(b"broken")
    with open_source(root, deferred_image=True) as src:
        frames = list(src)
    with pytest.raises(UserError) as err:
        frames[2].image  # noqa: B018
    assert str(err.value) == f"image {files[2]} is missing or not a readable image; re-export or remove it"
    files[4].unlink()  # a missing one is said in its turn, as without deferring
    got = []
    with open_source(root, deferred_image=True) as src, pytest.raises(UserError, match="is missing"):
        for f in src:
            got.append(f.index)
    assert got == [0, 1, 2, 3]
    assert _no_prefetch_threads()
