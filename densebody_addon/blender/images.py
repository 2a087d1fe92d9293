"""Image files through Blender's image API: PNG 8/16-bit, OpenEXR (float), plus .npy.

Arrays are (H, W, 3) in the project's convention (row 0 at the top); Blender stores rows
bottom-up, so rows are flipped on the way in and out. Images are tagged ``Non-Color`` so no
colour management touches the data.
"""
from __future__ import annotations

import errno
import os
import struct

import bpy
import numpy as np

FORMATS = {".png": "PNG", ".exr": "OPEN_EXR"}
READABLE = (".png", ".exr", ".jpg", ".jpeg")


def _format_of(path):
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS and ext != ".npy":
        raise ValueError(f"{path}: unsupported image type '{ext}' (expected .png, .exr or .npy)")
    return ext


def _data_output_scene(file_format: str, depth: str):
    """The scene set to write data, not pictures: RGB of ``file_format`` at ``depth`` bits,
    no view transform, look or exposure (values reach the file as they are)."""
    scene = bpy.context.scene
    settings = scene.render.image_settings
    settings.file_format = file_format
    settings.color_mode = "RGB"
    settings.color_depth = depth
    if file_format == "OPEN_EXR":
        settings.exr_codec = "ZIP"
    if hasattr(settings, "color_management"):
        settings.color_management = "FOLLOW_SCENE"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.display_settings.display_device = "sRGB"
    return scene


def _why_not_writable(path) -> str:
    """The file system's reason a file could not be written at ``path`` ("" if none is
    seen): Blender's save says only that it failed."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return os.strerror(errno.ENOENT) + f" ({folder})"
    try:
        st = os.statvfs(folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    if st.f_flag & os.ST_RDONLY:
        return os.strerror(errno.EROFS)
    if st.f_bavail == 0 or (st.f_files and st.f_favail == 0):   # btrfs, vfat count no inodes
        return os.strerror(errno.ENOSPC)
    if not os.access(folder, os.W_OK):
        return os.strerror(errno.EACCES)
    return ""


_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_EXR_LINES = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}


def _exr_complete(fh, size: int) -> bool:
    """Whether a scan-line OpenEXR file of ``size`` bytes holds all its chunks: the header's
    dataWindow and compression give the chunk count; the offset table's last chunk must end
    at the file's end (a truncated file ends inside one)."""
    head = fh.read(min(size, 1 << 16))
    if head[:4] != b"\x76\x2f\x31\x01":
        return False
    if head[5] & 0x1A:      # tiled, deep or multi-part: not Blender's; not judged here
        return True
    at, window, lines = 8, None, None
    while at < len(head) and head[at] != 0:
        name_end = head.index(b"\0", at)
        type_end = head.index(b"\0", name_end + 1)
        (length,) = struct.unpack_from("<i", head, type_end + 1)
        value = type_end + 5
        name = head[at:name_end]
        if name == b"dataWindow":
            window = struct.unpack_from("<4i", head, value)
        elif name == b"compression":
            lines = _EXR_LINES.get(head[value])
        at = value + length
    if window is None or lines is None or at >= len(head):
        return False
    chunks = -(-(window[3] - window[1] + 1) // lines)
    table = at + 1
    fh.seek(table)
    offsets = struct.unpack(f"<{chunks}Q", fh.read(8 * chunks))
    last = max(offsets)
    if last + 8 > size:
        return False
    fh.seek(last)
    _, length = struct.unpack("<ii", fh.read(8))
    return last + 8 + length == size


def _written_whole(path) -> bool:
    """Whether the image file Blender wrote at ``path`` is complete: on a full disk its save
    reports success and leaves a truncated or empty file. The format is told by the file's
    first bytes, not its name (DenseBody's maps are PNG named after their .jpg frames; crops
    of .bmp or .tif frames are PNG): PNG ends with its IEND chunk, JPEG with its end-of-image
    marker, OpenEXR with the end of its last chunk; anything else is not whole."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            magic = fh.read(8)
            if magic[:4] == b"\x76\x2f\x31\x01":
                fh.seek(0)
                return _exr_complete(fh, size)
            if magic == b"\x89PNG\r\n\x1a\n":
                tail = _PNG_END
            elif magic[:2] == b"\xff\xd8":
                tail = b"\xff\xd9"
            else:
                return False
            if size < len(magic) + len(tail):
                return False
            fh.seek(size - len(tail))
            return fh.read() == tail
    except (OSError, ValueError, IndexError, struct.error):   # a header cut short
        return False


def blender_save(save, tmp, path) -> None:
    """``save()`` (Blender's image save) writing the temporary ``tmp`` of ``path``; a failure
    is the OSError it is (a full disk, a read-only or vanished folder), naming ``path``, and
    leaves no temporary. Blender either raises a RuntimeError without the errno or, on a full
    disk, says nothing and leaves a truncated file: the file is checked whole
    (:func:`_written_whole`) before it may be renamed into place."""
    try:
        save()
        failure = None if _written_whole(tmp) else "the file it wrote is incomplete"
    except RuntimeError as exc:
        failure = " ".join(str(exc).split())
    if failure is None:
        return
    reason = _why_not_writable(tmp) or failure
    try:
        os.remove(tmp)
    except OSError:
        pass
    code = errno.ENOSPC if reason == os.strerror(errno.ENOSPC) else errno.EIO
    raise OSError(code, f"Blender could not write the image: {reason}", os.fspath(path))


def save_image(path, rgb: np.ndarray, bits: int = 16) -> None:
    """Write rgb (H, W, 3); PNG values must be in [0, 1] (``bits`` 8 or 16); EXR is float32.

    Written to a temporary name first and renamed, so a file is whole or absent.
    """
    path = os.fspath(path)
    ext = _format_of(path)
    rgb = np.asarray(rgb, np.float32)
    tmp = path + ".part" + ext
    if ext == ".npy":
        np.save(tmp, rgb)
        os.replace(tmp, path)
        return
    if ext == ".png" and bits not in (8, 16):
        raise ValueError(f"PNG bit depth must be 8 or 16, not {bits}")
    img = image_from_array("densebody_map", rgb, float_buffer=not (ext == ".png" and bits == 8))
    scene = _data_output_scene(FORMATS[ext], str(bits) if ext == ".png" else "32")
    try:
        blender_save(lambda: img.save_render(tmp, scene=scene), tmp, path)
    finally:
        bpy.data.images.remove(img)
    os.replace(tmp, path)


def image_from_array(name, rgb: np.ndarray, float_buffer: bool = True, image=None):
    """A ``Non-Color`` Blender image holding rgb (H, W, 3) (row 0 at the top); ``image``: an
    existing one to overwrite (resized when needed)."""
    rgb = np.asarray(rgb, np.float32)
    h, w, _ = rgb.shape
    if image is None:
        image = bpy.data.images.new(name, w, h, alpha=False, float_buffer=float_buffer)
    elif tuple(image.size) != (w, h):
        image.scale(w, h)
    image.colorspace_settings.name = "Non-Color"
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb[::-1]
    image.pixels.foreach_set(rgba.ravel())
    image.update()
    return image


def image_to_array(image) -> np.ndarray:
    """(H, W, 3) float32 of a Blender image, row 0 at the top."""
    w, h = image.size
    px = np.empty(w * h * image.channels, np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, image.channels)[::-1, :, :3].copy()


def load_image(path) -> np.ndarray:
    """Read an image written by :func:`save_image` (or any PNG/EXR/JPEG) as (H, W, 3)
    float32."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in READABLE:
        ext = _format_of(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    if ext == ".npy":
        return np.load(path, allow_pickle=False).astype(np.float32)
    img = bpy.data.images.load(path, check_existing=False)
    try:
        img.colorspace_settings.name = "Non-Color"
        return image_to_array(img)
    finally:
        bpy.data.images.remove(img)


def save_position_map(path, maps, index: int = 0, bits: int = 16) -> str:
    """Write one position map, and beside it (``<path>.json``) what decodes it to metres.

    maps: an ``EncodedMaps`` (PNG needs encoded values in [0, 1]) or metric float maps
    (N, S, S, 3) / (S, S, 3) for .exr and .npy. Returns the sidecar's path.
    """
    import json
    from ..core.posmap import EncodedMaps
    path = os.fspath(path)
    ext = _format_of(path)
    if isinstance(maps, EncodedMaps):
        rgb = maps.maps[index]
        info = {"encoding": maps.encoding, "offset": maps.offset[index].tolist(),
                "scale": maps.scale[index].tolist()}
    else:
        if ext == ".png":
            raise ValueError(f"{path}: PNG holds values in [0, 1]; encode the maps first "
                             "(encoding='bbox' or 'range')")
        arr = np.asarray(maps)
        rgb = arr[index] if arr.ndim == 4 else arr
        info = {"encoding": "float", "offset": [0.0] * 3, "scale": [1.0] * 3}
    info["bits"] = bits if ext == ".png" else None
    info["decode"] = "x = offset + value * scale on pixels of the template's mask"
    save_image(path, rgb, bits)
    sidecar = path + ".json"
    with open(sidecar + ".part", "w") as fh:
        json.dump(info, fh, indent=1)
    os.replace(sidecar + ".part", sidecar)
    return sidecar


def load_position_map(path, mask: np.ndarray, rgb: np.ndarray = None, dataset=None):
    """Read a map written by :func:`save_position_map` (or a dataset job's map: ``dataset`` =
    its folder OUT) as an ``EncodedMaps`` of one map (``rgb``: its pixels, when they have been
    read already). Decode parameters by ``core.mapfile``; ``mapfile.MapFileError`` (a
    ValueError, one line) when they are missing or bad."""
    from ..core import mapfile
    path = os.fspath(path)
    params = mapfile.decode_parameters(path, dataset)
    if params is None:
        raise mapfile.UnknownUnitsError(f"{path}: no decode parameters (no "
                                        f"{os.path.basename(mapfile.sidecar_path(path))} beside "
                                        "it)")
    rgb = mapfile.read_stored(path, load_image) if rgb is None else rgb
    return params.encoded(rgb, mask)


def read_map(path, dataset=None, map_units: bool = False):
    """A map file (PNG / EXR / .npy) and its decode parameters: ``core.mapfile.read_map`` with
    Blender's image reader (``map_units``: accept a map without them, as stored)."""
    from ..core import mapfile
    return mapfile.read_map(path, dataset, map_units, load_image)


class MapWriter:
    """Writes many maps of one size and format fast: one Blender image and one set of scene
    settings for all of them (``save_image`` makes and removes an image per file).

    ``write(path, buffer)``: Blender's pixel buffer (S * S, 4) float32, row 0 at the bottom
    (``job.frames.FrameMaps``). PNG values in [0, 1] (8-bit ones are rounded to the nearest
    level, as Blender stores floats in a byte image), EXR float32 (``fmt``: png8, png16, exr).
    png8 also takes the levels themselves, (S, S, 3) uint8 with row 0 at the top (FrameMaps'
    kind u8, what fpng writes where it is installed: ``job/png.py``): level k goes in as
    k / 255 and Blender's rounding brings back k, so both writers store the same pixels.
    Each file goes to a temporary name in its folder first, then is renamed.
    """

    def __init__(self, size: int, fmt: str, tmp_dir=None):
        self.size, self.fmt, self.tmp_dir = int(size), fmt, tmp_dir
        if fmt not in ("png8", "png16", "exr"):
            raise ValueError(f"MapWriter writes png8, png16 or exr, not {fmt!r}")
        self._scene = _data_output_scene("PNG" if fmt.startswith("png") else "OPEN_EXR",
                                         {"png8": "8", "png16": "16", "exr": "32"}[fmt])
        self._image = self._new_image()

    def _new_image(self):
        image = bpy.data.images.new("densebody_map_writer", self.size, self.size, alpha=False,
                                    float_buffer=self.fmt != "png8")
        image.colorspace_settings.name = "Non-Color"
        return image

    def write(self, path, buffer) -> None:
        from ..core.files import temporary_name
        path = os.fspath(path)
        head, tail = os.path.split(path)
        if head:
            os.makedirs(head, exist_ok=True)
        ext = os.path.splitext(tail)[1] or ".png"
        tmp = temporary_name(path, self.tmp_dir) + ext
        if len(self._image.pixels) != self.size * self.size * 4:
            # a Cycles bake in between (--engine blender) frees every image's pixel buffer,
            # and this one's file (a temporary, renamed since) cannot bring it back
            bpy.data.images.remove(self._image)
            self._image = self._new_image()
        buffer = np.asarray(buffer)
        if buffer.dtype == np.uint8:       # levels, top-down (S, S, 3): Blender's buffer
            px = np.ones((self.size, self.size, 4), np.float32)
            np.divide(buffer[::-1], np.float32(255), out=px[..., :3])
            buffer = px
        self._image.pixels.foreach_set(np.ascontiguousarray(buffer, np.float32).reshape(-1))
        if self.fmt == "png8":
            # the image's own save: the same bytes as save_render here, 1 ms sooner (no scene
            # colour management pass)
            self._image.filepath_raw = tmp
            self._image.file_format = "PNG"
            blender_save(self._image.save, tmp, path)
        else:
            blender_save(lambda: self._image.save_render(tmp, scene=self._scene), tmp, path)
        os.replace(tmp, path)

    def close(self):
        if self._image is not None:
            bpy.data.images.remove(self._image)
            self._image = None


class UnreadableImage(ValueError):
    """An image file Blender cannot decode (its loader returns an empty image, no error), or
    one cut short (its loader decodes what is there and leaves the rest grey)."""


def _cut_short(path) -> str:
    """Why the PNG or JPEG file at ``path`` ends before its image does ("" if it does not,
    or is neither): a copy or a download broken off, a disk that filled while frames were
    extracted. Walked by its own structure, so data after the image's end (some cameras'
    trailers) is no matter: PNG's chunks up to IEND; JPEG's segments up to the first scan,
    then its end-of-image marker (0xFF 0xD9 cannot occur in a scan's coded data: a 0xFF
    there is followed by 0x00 or a restart marker)."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        head = fh.read(8)
        if head == b"\x89PNG\r\n\x1a\n":
            at = 8
            while at + 8 <= size:
                fh.seek(at)
                length, kind = struct.unpack(">I4s", fh.read(8))
                if kind == b"IEND":
                    return ""
                at += 12 + length
            return "cut short: no IEND chunk (a PNG file's end)"
        if head[:2] != b"\xff\xd8":
            return ""
        data = head + fh.read()
    at = 2
    while at + 4 <= len(data):
        if data[at] != 0xFF:          # stray bytes before a marker: libjpeg skips them too
            at = data.find(b"\xff", at)
            if at < 0:
                break
            continue
        marker = data[at + 1]
        if marker == 0xFF:                         # fill byte before a marker
            at += 1
        elif marker == 0xD9:
            return ""
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:
            at += 2
        elif marker == 0xDA:                       # the first scan: its coded data follow
            start = at + 2 + int.from_bytes(data[at + 2:at + 4], "big")
            return "" if data.find(b"\xff\xd9", start) >= 0 else \
                "cut short: no end-of-image marker (a JPEG file's end)"
        else:
            at += 2 + int.from_bytes(data[at + 2:at + 4], "big")
    return "cut short: no end-of-image marker (a JPEG file's end)"


def crop_frame(src, dst, left: int, top: int, side: int, size: int, tmp_dir=None) -> None:
    """The square ``side`` x ``side`` crop of the image file ``src`` whose top-left pixel is
    (``left``, ``top``) (black where it leaves the frame), resized by Blender to ``size`` and
    saved to ``dst`` in the format its extension names (JPEG or PNG), through a temporary name.
    Pixel values are copied as stored (no colour conversion). A file that does not decode is
    an :class:`UnreadableImage` (Blender would give a black crop of it), as is a PNG or JPEG
    cut short (a crop grey where the file ended)."""
    from ..core.files import temporary_name
    src, dst = os.fspath(src), os.fspath(dst)
    try:
        why = _cut_short(src)
    except OSError as exc:
        raise UnreadableImage(f"{src}: {exc.strerror or exc}") from None
    if why:
        raise UnreadableImage(f"{src}: {why}")
    try:
        img = bpy.data.images.load(src, check_existing=False)
    except RuntimeError as exc:
        raise UnreadableImage(f"{src}: {' '.join(str(exc).split())}") from None
    crop = None
    try:
        w, h = img.size
        channels = img.channels
        if not (w and h and channels):     # a corrupt file "loads" as an empty image
            raise UnreadableImage(f"{src}: not an image Blender can decode")
        px = np.empty(w * h * channels, np.float32)
        img.pixels.foreach_get(px)
        frame = px.reshape(h, w, channels)[::-1]                 # row 0 at the top
        out = np.zeros((side, side, 4), np.float32)
        out[..., 3] = 1.0
        x0, y0 = max(left, 0), max(top, 0)
        x1, y1 = min(left + side, w), min(top + side, h)
        if x1 > x0 and y1 > y0:
            c = min(channels, 3)
            out[y0 - top:y1 - top, x0 - left:x1 - left, :c] = frame[y0:y1, x0:x1, :c]
            if channels < 3:   # grey frames: one value for R, G, B
                out[y0 - top:y1 - top, x0 - left:x1 - left, 1:3] = frame[y0:y1, x0:x1, :1]
        crop = bpy.data.images.new("densebody_crop", side, side, alpha=False)
        crop.colorspace_settings.name = img.colorspace_settings.name
        crop.pixels.foreach_set(out[::-1].ravel())
        if side != size:
            crop.scale(size, size)
        ext = os.path.splitext(dst)[1].lower()
        head = os.path.dirname(dst)
        if head:
            os.makedirs(head, exist_ok=True)
        tmp = temporary_name(dst, tmp_dir) + ext
        crop.filepath_raw = tmp
        crop.file_format = "JPEG" if ext in (".jpg", ".jpeg") else "PNG"
        blender_save(crop.save, tmp, dst)
        os.replace(tmp, dst)
    finally:
        bpy.data.images.remove(img)
        if crop is not None:
            bpy.data.images.remove(crop)
