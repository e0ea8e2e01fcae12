"""PNG encoding of uint8 frames, a whole (N, H, W, C) stack at once.

PIL and OpenCV spend ~0.4-0.7 ms per 84x84 frame choosing scanline filters, which would make
image encoding the whole cost of ingest. Here every frame is an unfiltered PNG whose IDAT is a
zlib stream: at level 0 ("stored" deflate blocks, the default) the stack is laid out with numpy
in one buffer and only the two checksums are computed per frame; the bytes are then compressed
by Parquet. Levels 1-9 run zlib per frame for smaller files. Every decoder reads both.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOR_TYPE = {1: 0, 3: 2, 4: 6}  # grey, RGB, RGBA
_IEND = struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND"))
_STORED_BLOCK = 65535  # largest stored deflate block


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def _scanlines(images: np.ndarray) -> np.ndarray:
    """(N, H, W, C) -> (N, H * (W*C + 1)): each row prefixed with filter type 0 (None)."""
    n, height = images.shape[:2]
    rows = np.zeros((n, height, images[0, 0].size + 1), np.uint8)
    rows[:, :, 1:] = images.reshape(n, height, -1)
    return rows.reshape(n, -1)


def encode_png_stack(images: np.ndarray, level: int = 0) -> list[bytes] | tuple[np.ndarray, int]:
    """Encode N same-sized uint8 frames. Returns an (N, S) uint8 array of N PNGs of S bytes each
    at level 0, or a list of N bytes objects at levels 1-9."""
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] not in _COLOR_TYPE:
        raise ValueError(f"frames must be (N, H, W, 1|3|4) uint8, got {images.shape} {images.dtype}")
    n, height, width, channels = images.shape
    head = _SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, _COLOR_TYPE[channels], 0, 0, 0))
    raw = _scanlines(images)
    if level:
        return [head + _chunk(b"IDAT", zlib.compress(r.tobytes(), level)) + _IEND for r in raw]
    return _stored_stack(head, raw)


def _stored_stack(head: bytes, raw: np.ndarray) -> np.ndarray:
    n, size = raw.shape
    starts = range(0, size, _STORED_BLOCK)
    zlen = 2 + sum(5 + min(_STORED_BLOCK, size - s) for s in starts) + 4  # header, blocks, adler32
    idat = len(head)  # offset of the IDAT chunk
    total = idat + 8 + zlen + 4 + len(_IEND)
    out = np.empty((n, total), np.uint8)
    out[:, :idat] = np.frombuffer(head, np.uint8)
    out[:, idat : idat + 8] = np.frombuffer(struct.pack(">I", zlen) + b"IDAT", np.uint8)
    pos = idat + 8
    out[:, pos : pos + 2] = (0x78, 0x01)  # zlib header: deflate, 32K window, no dictionary
    pos += 2
    for s in starts:
        length = min(_STORED_BLOCK, size - s)
        final = 1 if s + length == size else 0
        out[:, pos : pos + 5] = np.frombuffer(struct.pack("<BHH", final, length, length ^ 0xFFFF), np.uint8)
        out[:, pos + 5 : pos + 5 + length] = raw[:, s : s + length]
        pos += 5 + length
    out[:, -len(_IEND) :] = np.frombuffer(_IEND, np.uint8)
    adler = np.array([zlib.adler32(r) for r in raw], ">u4")
    out[:, pos : pos + 4] = adler.view(np.uint8).reshape(n, 4)
    crc = np.array([zlib.crc32(row[idat + 4 : pos + 4]) for row in out], ">u4")
    out[:, pos + 4 : pos + 8] = crc.view(np.uint8).reshape(n, 4)
    return out
