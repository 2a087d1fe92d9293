"""Files written whole or not at all, and the same bytes for the same content.

``np.savez`` stamps each member with the current time, so two runs of the same job would
write different bytes; :func:`save_npz` fixes the stamp. Every writer here goes through a
temporary name in the same folder and ``os.replace``.
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile

import numpy as np

__all__ = ["zip_bomb", "save_npz", "save_npy", "save_json", "save_text", "temporary_name",
           "file_sha256"]

_EPOCH = (1980, 1, 1, 0, 0, 0)


def temporary_name(path, tmp_dir=None) -> str:
    """A name for writing ``path`` before renaming it there, unique per process (workers
    share folders): beside it, or in ``tmp_dir`` (on the same file system), a folder of the
    writer's own that a sweep can empty without reading file names."""
    head, tail = os.path.split(os.fspath(path))
    if tmp_dir is not None:
        return os.path.join(os.fspath(tmp_dir), f"{os.getpid()}-{tail}")
    return os.path.join(head, f".{tail}.{os.getpid()}.part")


# a compressed .npz member may unpack to at most this many times its packed size once it is
# larger than BOMB_FLOOR bytes: float arrays deflate to 0.8-0.95 of their size, a lookup's
# sorted triangle indices 68-fold at 4096 px; zeros deflate a thousandfold (bzip2: far more)
BOMB_RATIO, BOMB_FLOOR = 200, 1 << 24


def zip_bomb(info: zipfile.ZipInfo) -> str:
    """Why the zip member ``info`` must not be unpacked ("" if it may): one that would
    inflate far beyond anything an array packs to, as a zip bomb does."""
    if info.compress_type == zipfile.ZIP_STORED or info.file_size <= BOMB_FLOOR:
        return ""
    if info.file_size > BOMB_RATIO * max(info.compress_size, 1):
        return (f"a member of {info.file_size:,} bytes packed into {info.compress_size:,} "
                "(a zip bomb, not an array)")
    return ""


def save_npz(path, arrays: dict, compress: bool = False, tmp_dir=None) -> None:
    """Plain arrays (no pickles) as an .npz that ``np.load`` reads, with fixed timestamps."""
    path = os.fspath(path)
    tmp = temporary_name(path, tmp_dir)
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(tmp, "w", compression=mode, allowZip64=True) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_EPOCH)
            info.compress_type = mode
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)


def save_npy(path, array, allow_pickle: bool = False, tmp_dir=None) -> None:
    path = os.fspath(path)
    tmp = temporary_name(path, tmp_dir)
    with open(tmp, "wb") as fh:
        np.lib.format.write_array(fh, np.asanyarray(array), allow_pickle=allow_pickle)
    os.replace(tmp, path)


def save_text(path, text: str, tmp_dir=None) -> None:
    path = os.fspath(path)
    tmp = temporary_name(path, tmp_dir)
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def save_json(path, data, tmp_dir=None) -> None:
    save_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n", tmp_dir)


def file_sha256(path) -> str:
    """A file's sha256, read in blocks (annot.h5 files run to gigabytes)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
