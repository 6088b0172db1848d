"""Checking and decoding downloaded bytes: magic bytes, Pillow decoding with a decompression-bomb guard,
EXIF orientation, RGB conversion, minimum size, resize policy, perceptual hash.

Accepted: JPEG, PNG, WebP and GIF (first frame). CMYK, L, LA, P (palette), RGBA and others become RGB
(transparency composited on white). A cut-out (transparency that leaves some pixel under the cut-out level,
:func:`~miner_core.io.images.cutout_rgba`) also keeps its RGBA pixels, upright and resized as the RGB, so that
the downloader stores it as a PNG whose alpha the masks stage takes as the mask. Frames: (H, W, 3) uint8,
row = y; RGBA (H, W, 4).
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from miner_core.io.images import cutout_rgba, to_rgb
from miner_core.io.phash import perceptual_hash

MAGIC = {
    "jpeg": (b"\xff\xd8\xff",),
    "png": (b"\x89PNG\r\n\x1a\n",),
    "gif": (b"GIF87a", b"GIF89a"),
    "webp": (b"RIFF",),  # plus "WEBP" at offset 8
}


class Refused(Exception):
    """Bytes that are not a usable image; the message is the recorded reason."""


def sniff(data: bytes) -> str:
    """The image format named by the magic bytes; Refused when none matches."""
    for fmt, prefixes in MAGIC.items():
        if any(data.startswith(p) for p in prefixes) and (fmt != "webp" or data[8:12] == b"WEBP"):
            return fmt
    raise Refused("not a JPEG, PNG, WebP or GIF file (magic bytes)")


@dataclass(frozen=True)
class Decoded:
    """A decoded image: RGB pixels, the original format and size, and the 64-bit perceptual hash (hex)."""

    rgb: NDArray[np.uint8]
    format: str
    original_size: tuple[int, int]
    phash: str
    unchanged: bool = False  # an RGB JPEG kept as it came: its original bytes can be stored as they are
    rgba: NDArray[np.uint8] | None = None  # a cut-out's (H, W, 4) straight (not composited) RGBA, else None


def decode(data: bytes, min_side: int = 64, max_pixels: int = 40_000_000, max_side: int | None = 1024) -> Decoded:
    """Decode ``data`` (see the module docstring); ``max_pixels`` is the bomb guard, checked from the header
    before any pixel is decoded; ``max_side`` (None: keep) downsizes the longer side."""
    fmt = sniff(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            opened = Image.open(io.BytesIO(data))
            w, h = opened.size
            if w * h > max_pixels:
                raise Refused(f"decompression bomb guard: {w}x{h} exceeds {max_pixels} pixels")
            opened.seek(0)  # first frame of a GIF
            opened.load()
    except Refused:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise Refused(f"decompression bomb guard: {e}") from None
    except Exception as e:  # Pillow raises many kinds on truncated or corrupt files
        raise Refused(f"cannot decode {fmt.upper()} ({type(e).__name__}: {e})") from None
    rotated = opened.getexif().get(0x0112, 1) not in (0, 1)
    unchanged = fmt == "jpeg" and opened.mode == "RGB" and not rotated
    im = to_rgb(opened)
    cut = cutout_rgba(opened)
    if min(im.size) < min_side:
        raise Refused(f"too small: {im.size[0]}x{im.size[1]} (minimum side {min_side})")
    if max_side is not None and max(im.size) > max_side:
        unchanged = False
        s = max_side / max(im.size)
        new = (max(1, round(im.size[0] * s)), max(1, round(im.size[1] * s)))
        im = im.resize(new, Image.Resampling.LANCZOS)
        cut = cut.resize(new, Image.Resampling.LANCZOS) if cut is not None else None
    return Decoded(np.asarray(im, dtype=np.uint8), fmt, (w, h), perceptual_hash(im), unchanged,
                   np.asarray(cut, dtype=np.uint8) if cut is not None else None)  # fmt: skip


def encode_jpeg(rgb: NDArray[np.uint8], quality: int = 95) -> bytes:
    """RGB pixels as JPEG bytes (what the store keeps after the resize policy)."""
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def encode_png(rgba: NDArray[np.uint8]) -> bytes:
    """(H, W, 4) RGBA pixels as PNG bytes (a cut-out, its alpha kept)."""
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG")
    return buf.getvalue()
