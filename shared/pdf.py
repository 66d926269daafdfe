"""A one-page PDF of images, filled rectangles, lines and Helvetica text: what a sheet to print needs.

Units are PDF points (1/72 inch, `MM` to a millimetre), the origin at the page's bottom-left
corner. An image is embedded with its own pixels (8-bit gray or RGB, zlib's FlateDecode) and
drawn at exactly the size asked, without interpolation, so the printed pixels are the file's.
Helvetica is one of the fonts every PDF reader has, so nothing is embedded for text. Written by
hand because it is this small; a PDF library would bring a dependency for four operators.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

MM = 72.0 / 25.4
PAPERS_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}


def _num(x: float) -> str:
    return f"{x:.4f}".rstrip("0").rstrip(".")


def _text_literal(text: str) -> str:
    # WinAnsiEncoding covers Latin-1; anything outside it would print as garbage, so it is refused.
    text.encode("latin-1")
    return "(" + text.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)") + ")"


class PdfPage:
    """One page; draw on it, then `save` or `tobytes`."""

    def __init__(self, width_pt: float, height_pt: float) -> None:
        self.width, self.height = float(width_pt), float(height_pt)
        self._ops: list[str] = []
        self._images: list[tuple[bytes, int, int, str]] = []  # (zlib data, w, h, colour space)

    def image(self, pixels: np.ndarray, x: float, y: float, w: float, h: float) -> None:
        """`pixels` ((H, W) gray or (H, W, 3) RGB, uint8) filling the box with bottom-left (x, y), w × h."""
        pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
        if pixels.ndim == 2:
            space = "/DeviceGray"
        elif pixels.ndim == 3 and pixels.shape[2] == 3:
            space = "/DeviceRGB"
        else:
            raise ValueError(f"an image must be (H, W) gray or (H, W, 3) RGB, not {pixels.shape}")
        self._images.append((zlib.compress(pixels.tobytes(), 9), pixels.shape[1], pixels.shape[0], space))
        self._ops.append(f"q {_num(w)} 0 0 {_num(h)} {_num(x)} {_num(y)} cm /Im{len(self._images)} Do Q")

    def rect(self, x: float, y: float, w: float, h: float, gray: float = 0.0) -> None:
        """A filled rectangle, bottom-left (x, y); gray 0 is black, 1 white."""
        self._ops.append(f"{_num(gray)} g {_num(x)} {_num(y)} {_num(w)} {_num(h)} re f")

    def line(self, x0: float, y0: float, x1: float, y1: float, width: float = 0.5, gray: float = 0.0) -> None:
        self._ops.append(f"{_num(gray)} G {_num(width)} w {_num(x0)} {_num(y0)} m {_num(x1)} {_num(y1)} l S")

    def text(self, x: float, y: float, size: float, text: str) -> None:
        """Helvetica at `size` points, its baseline starting at (x, y)."""
        self._ops.append(f"0 g BT /F1 {_num(size)} Tf {_num(x)} {_num(y)} Td {_text_literal(text)} Tj ET")

    def tobytes(self) -> bytes:
        content = zlib.compress("\n".join(self._ops).encode("latin-1"), 9)
        xobjects = " ".join(f"/Im{i} {5 + i} 0 R" for i in range(1, len(self._images) + 1))
        objects = [
            b"<< /Type /Catalog /Pages 2 0 R >>",
            b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
            (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {_num(self.width)} {_num(self.height)}] "
             f"/Resources << /Font << /F1 4 0 R >> /XObject << {xobjects} >> >> /Contents 5 0 R >>").encode(),
            b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica /Encoding /WinAnsiEncoding >>",
            _stream(b"", content),
        ]  # image i is object 5 + i
        for data, w, h, space in self._images:
            head = (f"/Type /XObject /Subtype /Image /Width {w} /Height {h} /ColorSpace {space} "
                    f"/BitsPerComponent 8 /Interpolate false").encode()
            objects.append(_stream(head, data))
        out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
        offsets = []
        for i, body in enumerate(objects, start=1):
            offsets.append(len(out))
            out += f"{i} 0 obj\n".encode() + body + b"\nendobj\n"
        xref = len(out)
        out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode()
        out += b"".join(f"{o:010d} 00000 n \n".encode() for o in offsets)
        out += f"trailer\n<< /Size {len(objects) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
        return bytes(out)

    def save(self, path: str | Path) -> None:
        Path(path).write_bytes(self.tobytes())


def _stream(head: bytes, data: bytes) -> bytes:
    return b"<< " + head + f" /Length {len(data)} /Filter /FlateDecode >>\nstream\n".encode() + data + \
        b"\nendstream"
