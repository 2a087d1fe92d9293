"""A PNG reader of our own for the tests, independent of Blender: zlib + the PNG filters.

Reads 8- and 16-bit RGB / RGBA, non-interlaced (what Blender writes); rows top-down as the file
stores them. Only for checking what the project writes with Blender's image API.
"""
import struct
import zlib

import numpy as np


def read_png(path):
    """(pixels (H, W, C) uint8 or uint16 as the file holds them, bit depth)."""
    with open(path, "rb") as fh:
        data = fh.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    pos, idat = 8, b""
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if interlace or ctype not in (2, 6) or depth not in (8, 16):
                raise ValueError(f"{path}: colour type {ctype}, depth {depth}, interlace "
                                 f"{interlace} not handled")
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    channels = 3 if ctype == 2 else 4
    bpp = channels * depth // 8
    stride = width * bpp
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, stride + 1)
    out = np.zeros((height, stride), np.int64)
    prev = np.zeros(stride, np.int64)
    for r in range(height):
        kind, line = raw[r, 0], raw[r, 1:].astype(np.int64)
        if kind == 0:
            cur = line
        elif kind == 2:
            cur = (line + prev) & 255
        else:   # sub, average and Paeth depend on the pixel to the left: byte by byte
            cur = np.zeros(stride, np.int64)
            for i in range(stride):
                a = cur[i - bpp] if i >= bpp else 0
                b = prev[i]
                c = prev[i - bpp] if i >= bpp else 0
                if kind == 1:
                    pred = a
                elif kind == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (line[i] + pred) & 255
        out[r] = cur
        prev = cur
    if depth == 16:
        pix = (out[:, 0::2] << 8) | out[:, 1::2]
        return pix.reshape(height, width, channels).astype(np.uint16), 16
    return out.reshape(height, width, channels).astype(np.uint8), 8


def write_png(path, pixels):
    """An 8-bit RGB PNG from pixels (H, W, 3) uint8, rows top-down, filter 0 (for tests)."""
    pixels = np.ascontiguousarray(pixels, np.uint8)
    h, w, _ = pixels.shape
    raw = b"".join(b"\x00" + pixels[r].tobytes() for r in range(h))

    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))
    with open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                 + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
