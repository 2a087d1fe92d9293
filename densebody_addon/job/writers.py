"""How a job's files are made: the map writer of its format (8-bit PNG through fpng, :mod:`.png`,
or Blender's image API where fpng does not import; the HDF5 store, :mod:`.store`; .npy), the
FrameMaps buffer each takes, the frame cropper and the Cycles baker (``--engine blender``).
Only these touch Blender, and only when the options need it."""
from __future__ import annotations

import os

import numpy as np

from ..core.files import save_npy

__all__ = ["NpyMapWriter", "PngMapWriter", "map_writer", "map_kind", "frame_maps",
           "png8_encoder", "encoder_of", "maps_need_bpy", "frame_cropper", "cycles_baker",
           "has_bpy", "import_bpy", "blender_version"]


def has_bpy() -> bool:
    """Whether Blender's Python API can be imported here (without importing it)."""
    import importlib.util
    import sys
    if "bpy" in sys.modules:
        return True
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):
        return False


def import_bpy():
    """``import bpy`` with Ctrl-C held back meanwhile (an interrupt inside bpy's start-up can
    crash the process) and this process's own Ctrl-C handling kept afterwards (bpy installs
    its own); a Ctrl-C that came meanwhile is acted on as soon as the import is done."""
    import signal
    handler = signal.getsignal(signal.SIGINT)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
    try:
        import bpy
    finally:
        if handler is not None:
            signal.signal(signal.SIGINT, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    return bpy


class NpyMapWriter:
    """``.npy`` maps (S, S, 3) float32, row 0 at the top: no Blender needed."""

    def __init__(self, tmp_dir=None):
        self.tmp_dir = tmp_dir
        self._folders = set()

    def write(self, path, buffer) -> None:
        _folder_of(path, self._folders)
        save_npy(path, np.asarray(buffer, np.float32), tmp_dir=self.tmp_dir)

    def close(self) -> None:
        pass


class PngMapWriter:
    """8-bit PNG maps through fpng (:mod:`.png`): ``write(path, rgb (S, S, 3) uint8)``."""

    def __init__(self, tmp_dir=None):
        from . import png
        self.tmp_dir, self._png = tmp_dir, png
        self._folders = set()

    def write(self, path, buffer) -> None:
        _folder_of(path, self._folders)
        self._png.write_png8(path, buffer, self.tmp_dir)

    def close(self) -> None:
        pass


def _folder_of(path, made: set) -> None:
    """The folder of ``path`` made, once per folder and writer (a stat per map otherwise)."""
    head = os.path.dirname(path)
    if head and head not in made:
        os.makedirs(head, exist_ok=True)
        made.add(head)


def blender_version():
    """The Blender whose image API would write here ("5.0.1"), without importing bpy when it
    is not imported yet (the bpy module's package version); None without Blender."""
    import sys
    if "bpy" in sys.modules:
        return sys.modules["bpy"].app.version_string.split()[0]
    if not has_bpy():
        return None
    import importlib.metadata
    try:
        return importlib.metadata.version("bpy")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def png8_encoder():
    """What writes 8-bit PNG maps here: "fpng X" where fpng imports (the fast one), else
    "blender X" (Blender's image API), else None."""
    from . import png
    fast = png.fpng_encoder()
    if fast is not None:
        return fast
    version = blender_version()
    return None if version is None else f"blender {version}"


def encoder_of(options):
    """What writes the maps' bytes of ``options``' format, as job.json records it (a folder is
    written by one encoder: another one is refused, see :func:`map_writer`): png8 -> fpng or
    Blender (their bytes differ, their pixels do not), h5 -> h5py and its HDF5; None for the
    formats only one writer writes."""
    if options.format == "png8":
        return png8_encoder()
    if options.format == "h5":
        from .store import h5py_version
        return h5py_version()
    return None


def maps_need_bpy(options) -> bool:
    """Whether writing the maps of ``options`` needs Blender (PNG 16-bit and EXR do, 8-bit PNG
    only without fpng)."""
    if options.format in ("npy", "h5"):
        return False
    if options.format == "png8":
        want = getattr(options, "encoder", None) or png8_encoder() or "blender"
        return want.startswith("blender")
    return True


def map_kind(options):
    """(FrameMaps kind, truncate) of ``options``: the buffer its writer takes."""
    if options.format == "png8":
        return "u8", options.layout == "densebody"
    if options.format == "npy":
        return "float", False
    if options.format == "h5":
        from .store import store_dtype
        return {"uint8": "u8", "uint16": "u16"}.get(store_dtype(options), "float"), False
    return "blender", False


def frame_maps(options, template):
    """The :class:`.frames.FrameMaps` of a job: made once, before workers fork."""
    from .frames import FrameMaps
    kind, truncate = map_kind(options)
    return FrameMaps(template, options.size, kind=kind, truncate=truncate)


def map_writer(options, tmp_dir=None, out=None):
    """The writer of ``options.format``: ``write(path, FrameMaps buffer)``, ``close()`` (and
    ``end_chunk(chunk, rows)`` for h5). The encoder job.json names (``options.encoder``) must
    be the one here: a folder is never written by two."""
    from .options import JobError
    want = getattr(options, "encoder", None)
    have = encoder_of(options)
    if want is not None and want != have:
        raise JobError(f"this job's maps are written by {want} (job.json), and this Python "
                       f"has {have or 'no writer for them'}: run it where {want} is (the "
                       "same environment as its first run), or into another --out")
    if options.format == "npy":
        return NpyMapWriter(tmp_dir)
    if options.format == "h5":
        from .store import StoreWriter
        return StoreWriter(options, out, tmp_dir)
    if options.format == "png8" and not (have or "").startswith("blender"):
        return PngMapWriter(tmp_dir)
    import_bpy()
    from ..blender.images import MapWriter
    return MapWriter(options.size, options.format, tmp_dir=tmp_dir)


def frame_cropper(options, out, tmp_dir=None):
    """``crop(imagename, relative path, left, top, side)`` for ``--images``, else None; a frame
    that does not decode is a :class:`.frames.FrameUnreadable` (its row is skipped)."""
    if not options.images:
        return None
    import_bpy()
    from ..blender import images
    from .options import normalise_name

    def crop(name, rel, left, top, side):
        from .frames import FrameUnreadable
        try:
            images.crop_frame(os.path.join(options.images, normalise_name(name)),
                              os.path.join(out, rel), int(left), int(top), int(side),
                              options.size, tmp_dir=tmp_dir)
        except images.UnreadableImage as exc:
            raise FrameUnreadable(str(exc)) from None
    return crop


def cycles_baker(options, template):
    """``bake(vertices (V, 3)) -> (S, S, 3)`` through Cycles for ``--engine blender``."""
    if options.engine != "blender":
        return None
    import_bpy()
    from ..blender import bake as bake_mod
    mask = template.mask(options.size)
    margin = template.lookup(options.size).margin

    def bake(vertices):
        baked, _ = bake_mod.bake_positions(template, vertices, options.size, margin)
        baked[~mask] = 0
        return baked
    return bake
