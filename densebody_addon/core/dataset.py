"""A finished dataset job's folder, read: ``annot_convert.npy`` (through the restricted
unpickler), ``mesh.npy`` / ``joints.npy`` memory-mapped, the template, and the rows as an
annot.h5 reader gives them. For a training script: NumPy only, no Blender. The job that writes
the folder is :mod:`densebody_addon.job`.
"""
from __future__ import annotations

import json
import os

import numpy as np

__all__ = ["DatasetError", "load_dataset", "ConvertedRows", "decode_map"]


class DatasetError(ValueError):
    """A job folder that cannot be read; the message names the file and the key."""


def load_dataset(out) -> dict:
    """A job's annotation, read without unpickling anything but plain arrays and strings
    (the restricted loader); ``mesh`` / ``joints`` memory-mapped when present; the template."""
    from . import pickles
    from .uvmap import UVTemplate
    import pickle
    path = os.path.join(os.fspath(out), "annot_convert.npy")
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                      else np.lib.format.read_array_header_2_0)(fh)
            if not header[2].hasobject:
                raise DatasetError(f"{path}: expected the pickled dict np.save writes, found "
                                   f"{header}")
            data = pickles.loads(fh.read(), path)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except (ValueError, pickle.UnpicklingError) as exc:
        if isinstance(exc, (DatasetError, pickles.UnsafePickleError)):
            raise       # both name the file already
        raise DatasetError(f"{path}: not an annot_convert.npy ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a dict, found {type(data).__name__}")
    for kind in ("mesh", "joints"):
        if kind in data:
            try:
                data[kind] = np.load(os.path.join(out, str(data[kind])), mmap_mode="r")
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{path}: key '{kind}': {data[kind]!r} cannot be read "
                                   f"({exc})") from None
    try:
        data["producer"] = json.loads(str(data["producer"]))
    except (KeyError, ValueError, RecursionError):
        raise DatasetError(f"{path}: key 'producer': expected the job's JSON record") from None
    if not isinstance(data["producer"], dict) or not isinstance(
            data["producer"].get("options", {}), dict):
        raise DatasetError(f"{path}: key 'producer': expected the job's JSON record (an object "
                           "with its options), found "
                           f"{type(data['producer']).__name__}")
    _check_rows(path, data)
    tpl_path = os.path.join(out, "uv_template.npz")
    if os.path.exists(tpl_path):
        data["template"] = UVTemplate.load(tpl_path)
    return data


ROW_KEYS = ("gt2d", "gt3d", "pose", "shape", "imagename", "mapname", "map_offset",
            "map_scale", "align_rotation", "align_scale", "align_translation", "align_centre",
            "image", "mesh", "joints")
ROW_SHAPES = {"gt2d": (14, 2), "gt3d": (14, 3), "pose": (72,), "shape": (10,),
              "map_offset": (3,), "map_scale": (3,), "align_rotation": (3, 3),
              "align_scale": (), "align_translation": (3,), "align_centre": (3,)}


def _check_rows(path, data) -> None:
    """One row per frame in every per-frame key, each of its shape: arrays of other lengths
    would pair one frame's pose with another's joints."""
    n = len(data["imagename"]) if "imagename" in data else None
    if n is None:
        raise DatasetError(f"{path}: key 'imagename': expected the frames' names, found none")
    for key in ROW_KEYS:
        if key not in data:
            continue
        value = data[key]
        shape = np.shape(value) if not isinstance(value, (list, tuple)) else (len(value),)
        if not shape or shape[0] != n:
            raise DatasetError(f"{path}: key '{key}': expected {n} rows (as 'imagename' has), "
                               f"found shape {shape}")
        tail = ROW_SHAPES.get(key)
        if tail is not None and tuple(shape[1:]) != tail:
            raise DatasetError(f"{path}: key '{key}': expected shape {(n,) + tail}, found "
                               f"{shape}")


class ConvertedRows:
    """A finished job's annot_convert.npy read like an annot.h5 (:meth:`rows` with the same
    keys, DenseBody's conventions already applied): its kept frames in order. ``base_dir``:
    where ``imagename`` is relative to (OUT itself when the job cropped the images into it).
    ``width`` / ``height``: the crop's side when the images were cropped, else the box of the
    frame's gt2d (the original size is not in the file)."""

    def __init__(self, path):
        out = os.path.dirname(os.path.abspath(os.fspath(path)))
        self.data = load_dataset(out)
        options = self.data["producer"].get("options", {})
        cropped = "image" in self.data
        self.names = [str(n) for n in self.data["image" if cropped else "imagename"]]
        self.base_dir = out if cropped else None
        self.side = int(options.get("size", 0)) if cropped else None
        for key in ("pose", "shape", "gt2d", "gt3d"):
            if key not in self.data:
                raise DatasetError(f"{path}: no '{key}' (expected a dataset job's annot_convert.npy)")

    def __len__(self):
        return len(self.data["pose"])

    def rows(self, a, b):
        d = self.data
        gt2d = np.asarray(d["gt2d"][a:b], np.float64)
        if self.side:
            size = np.full(len(gt2d), self.side)
        else:
            size = np.ceil(gt2d.reshape(len(gt2d), -1).max(axis=1) * 1.1).astype(np.int64)
        return {"pose": np.asarray(d["pose"][a:b], np.float64),
                "shape": np.asarray(d["shape"][a:b], np.float64), "gt2d": gt2d,
                "gt3d": np.asarray(d["gt3d"][a:b], np.float64), "width": size,
                "height": size, "imagename": self.names[a:b],
                "valid": np.ones(len(gt2d), bool)}


def decode_map(stored, offset, scale):
    """Stored map values (S, S, 3) (what the file holds, in [0, 1] for PNG) -> model or image
    units: ``offset + stored * scale`` (per axis)."""
    return np.asarray(offset)[None, None] + np.asarray(stored, np.float64) * np.asarray(scale)
