"""Files written whole or not at all, and the same bytes for the same content.

``np.savez`` stamps each member with the current time, so two runs of the same job would
write different bytes; :func:`save_npz` fixes the stamp. Every writer here goes through a
temporary name in the same folder and ``os.replace``.
"""
from __future__ import annotations

import json
import os
import zipfile

import numpy as np

__all__ = ["save_npz", "save_npy", "save_json", "save_text", "temporary_name"]

_EPOCH = (1980, 1, 1, 0, 0, 0)


def temporary_name(path) -> str:
    """A name beside ``path`` for writing it (unique per process: workers share folders)."""
    head, tail = os.path.split(os.fspath(path))
    return os.path.join(head, f".{tail}.{os.getpid()}.part")


def save_npz(path, arrays: dict, compress: bool = False) -> None:
    """Plain arrays (no pickles) as an .npz that ``np.load`` reads, with fixed timestamps."""
    path = os.fspath(path)
    tmp = temporary_name(path)
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(tmp, "w", compression=mode, allowZip64=True) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_EPOCH)
            info.compress_type = mode
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)


def save_npy(path, array, allow_pickle: bool = False) -> None:
    path = os.fspath(path)
    tmp = temporary_name(path)
    with open(tmp, "wb") as fh:
        np.lib.format.write_array(fh, np.asanyarray(array), allow_pickle=allow_pickle)
    os.replace(tmp, path)


def save_text(path, text: str) -> None:
    path = os.fspath(path)
    tmp = temporary_name(path)
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def save_json(path, data) -> None:
    save_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
