"""Perceptual hashes: whether two images are one photograph resized, re-encoded or recoloured (the duplicate
rule of the acquisition and of a mined folder)."""

from __future__ import annotations

from PIL import Image

NEAR_DUPLICATE_BITS = 4
"""Perceptual-hash bits within which two images are one photograph (resized, re-encoded, recoloured): the
duplicate rule of the acquisition and of a mined folder. Measured 2026-12-22: a photo and its copy scaled to
6000 x 4500 or converted to CMYK differ by 0 bits; the nearest distinct views by 8 (two of the dino's 24
photographs) and 14-16 (the demo's and the ladder's synthetic worlds)."""


def perceptual_hash(im: Image.Image) -> str:
    """The 64-bit DCT perceptual hash (``imagehash.phash``) of ``im`` as hex."""
    import imagehash

    return str(imagehash.phash(im))


def phash_distance(a: str, b: str) -> int:
    """Hamming distance between two hex perceptual hashes."""
    return int(bin(int(a, 16) ^ int(b, 16)).count("1"))
