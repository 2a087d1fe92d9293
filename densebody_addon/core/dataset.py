"""The dataset job's logic: annot.h5 rows -> aligned bodies -> UV position maps + annotation.

NumPy only (h5py through :mod:`.annot`); the image files are written by a ``write_map``
function the caller passes (Blender's image API in ``blender_scripts/bake_dataset.py``; ``.npy``
needs none). So a training script can use :func:`load_dataset` and a job can be planned,
checked and merged without Blender.

Layout of a job's folder OUT::

    job.json             options and input hashes (a second run must match them)
    uv_template.npz      the template used, with its lookup at the job's size
    maps/<imagename>     one map per kept row (extension by format)
    parts/chunk-NNNNNN.npy   per chunk of CHUNK rows: what the annotation needs (done marker)
    parts/mesh-NNNNNN.npy, parts/joints-NNNNNN.npy   (--mesh, until merged)
    annot_convert.npy    the annotation, once every chunk is done (np.load(...).item())
    mesh.npy, joints.npy (--mesh)   (N, V, 3) / (N, 14, 3) float32, aligned frame
    report.json          counts, skipped rows and why
    *.log                progress and timings (the only files that differ between runs)

Chunks are fixed by row numbers (not by workers or shards), and a chunk's files depend only on
its rows, so an interrupted job resumes where it stopped and ends with the same bytes as an
uninterrupted one; shards of a job array split the chunks.
"""
from __future__ import annotations

import json
import os
import socket
from dataclasses import asdict, dataclass, field

import numpy as np

from . import align as align_mod
from .files import save_json, save_npy, temporary_name

__all__ = ["JobOptions", "JobError", "CHUNK", "chunks_of", "shard_of", "process_chunk", "FrameMaps",
           "merge", "load_dataset", "JobLock", "PART_DTYPE", "FORMAT_EXT"]

CHUNK = 64            # rows per chunk: one LBS batch, one part file
JOB_FORMAT = "densebody-dataset-1"
FORMAT_EXT = {"png8": ".png", "png16": ".png", "exr": ".exr", "npy": ".npy"}
SKIP_NONFINITE = "non-finite values in pose, shape, gt2d, gt3d, height or width"

PART_DTYPE = np.dtype([
    ("row", "<i8"), ("kept", "?"), ("reflected", "?"), ("gt2d", "<f8", (14, 2)),
    ("gt3d", "<f8", (14, 3)), ("map_offset", "<f8", (3,)), ("map_scale", "<f8", (3,)),
    ("align_rotation", "<f8", (3, 3)), ("align_scale", "<f8"), ("align_translation", "<f8", (3,)),
    ("align_centre", "<f8", (3,)), ("crop", "<i8", (3,))])


class JobError(ValueError):
    """Bad input or options for the job; the message names the file or option."""


@dataclass
class JobOptions:
    size: int = 256
    format: str = "png8"
    encoding: str = "bbox"         # bbox | fixed | float
    align: str = "image"           # image | none
    mesh: bool = False
    layout: str = "default"        # default | densebody
    engine: str = "lookup"         # lookup | blender
    limit: int = None
    value_range: list = None       # fixed encoding: [lo (3), hi (3)]
    images: str = None             # folder of the frames: crops written to OUT/images/
    crop_margin: int = 40          # DenseBody's margin around the 2D joints, in frame pixels
    inputs: dict = field(default_factory=dict)   # name -> sha256 of annot, model, template

    def check(self):
        if self.format not in FORMAT_EXT:
            raise JobError(f"--format: expected one of {sorted(FORMAT_EXT)}, found {self.format!r}")
        if self.encoding not in ("bbox", "fixed", "float"):
            raise JobError(f"--encoding: expected bbox, fixed or float, found {self.encoding!r}")
        if self.encoding == "float" and self.format.startswith("png"):
            raise JobError("--encoding float needs --format exr or npy (PNG holds [0, 1])")
        if self.align not in ("image", "none"):
            raise JobError(f"--align: expected image or none, found {self.align!r}")
        if self.layout == "densebody" and (self.format, self.encoding) != ("png8", "bbox"):
            raise JobError("--layout densebody writes DenseBody's own maps: 8-bit PNG, per-mesh "
                           "box (--format png8 --encoding bbox)")
        if self.size < 8 or self.size > 8192:
            raise JobError(f"--size: expected 8..8192, found {self.size}")
        return self

    def to_json(self) -> dict:
        return dict(asdict(self), format_version=JOB_FORMAT)


# ---- plan ----------------------------------------------------------------------------------
def chunks_of(num_rows: int, limit: int = None):
    """The job's chunks: (index, first row, end row), fixed by row numbers."""
    n = num_rows if limit is None else min(num_rows, int(limit))
    return [(c, a, min(n, a + CHUNK)) for c, a in enumerate(range(0, n, CHUNK))]


def shard_of(chunks, shard: int, count: int):
    """Shard ``shard`` of ``count``: a contiguous run of the chunks."""
    if not 0 <= shard < count:
        raise JobError(f"--shard: expected K/N with 0 <= K < N, found {shard}/{count}")
    lo, hi = len(chunks) * shard // count, len(chunks) * (shard + 1) // count
    return chunks[lo:hi]


def part_path(out, chunk: int, kind: str = "chunk") -> str:
    return os.path.join(out, "parts", f"{kind}-{chunk:06d}.npy")


def map_name(imagename: str, options: JobOptions) -> str:
    """A map's path relative to OUT: maps/ mirroring imagename (DenseBody: imagename itself)."""
    if options.layout == "densebody":
        return os.path.join("maps", imagename)
    return os.path.join("maps", os.path.splitext(imagename)[0] + FORMAT_EXT[options.format])


# ---- one chunk -----------------------------------------------------------------------------
class FrameMaps:
    """One map at a time, straight into the buffer an image writer takes.

    ``image=True``: Blender's pixel layout, (S * S, 4) float32 with row 0 at the *bottom* and a
    fourth column (1 on the mask, 0 off it; RGB files do not store it); ``False``: (S, S, 3)
    with row 0 at the top (``.npy``). One sparse product per map (scipy), from vertex values
    already encoded: every pixel of a map is a convex combination of vertex values
    (barycentric weights, margin means), so the map of encoded vertices is the encoded map.
    """

    def __init__(self, template, size: int, image: bool):
        from .posmap import image_rows
        self.size, self.image = int(size), image
        self.mask = template.mask(size)
        rows = image_rows(template.lookup(size), template.faces, template.num_vertices,
                          np.float32)
        if image:   # Blender's rows run bottom-up
            order = np.arange(size * size).reshape(size, size)[::-1].reshape(-1)
            rows = rows[order]
        self.rows = rows.tocsr()
        self._values = np.ones((template.num_vertices, 4 if image else 3), np.float32)

    def render(self, values) -> np.ndarray:
        """values (V, 3) -> one map buffer (see the class docstring)."""
        self._values[:, :3] = values
        out = self.rows @ self._values
        return out if self.image else out.reshape(self.size, self.size, 3)

    def from_map(self, rgb) -> np.ndarray:
        """An (S, S, 3) top-down map (e.g. a Cycles bake) -> the same kind of buffer."""
        rgb = np.asarray(rgb, np.float32)
        if not self.image:
            return rgb
        out = np.zeros((self.size, self.size, 4), np.float32)
        out[..., :3] = rgb[::-1]
        out[..., 3] = self.mask[::-1]
        return out.reshape(-1, 4)


def crop_box(gt2d, height, margin: int = 40):
    """DenseBody's square crop around a frame's 2D joints: (left, top, side) in frame pixels
    (origin top left), from gt2d (14, 2) in the y-up convention; integers, so the same crop
    comes out wherever it is computed."""
    x = gt2d[:, 0]
    y = height - gt2d[:, 1]                                     # back to y down
    side = int(np.ceil(max(np.ptp(x), np.ptp(y)) + 2 * margin))
    left = int(np.floor(0.5 * (x.min() + x.max()) - side / 2))
    top = int(np.floor(0.5 * (y.min() + y.max()) - side / 2))
    return left, top, max(side, 1)


def image_name(imagename: str) -> str:
    return os.path.join("images", imagename)


def _value_range(options):
    if options.value_range is None:
        raise JobError("--encoding fixed needs --value-range LO_X LO_Y LO_Z HI_X HI_Y HI_Z")
    return np.asarray(options.value_range[:3], float), np.asarray(options.value_range[3:], float)


def encoding_of(options: JobOptions, vertices):
    """(offset (N, 3), scale (N, 3)) of a chunk: ``value = offset + stored * scale``."""
    n = len(vertices)
    if options.encoding == "float":
        return np.zeros((n, 3)), np.ones((n, 3))
    if options.encoding == "fixed":
        lo, hi = _value_range(options)
        lo, hi = np.broadcast_to(lo, (n, 3)), np.broadcast_to(hi, (n, 3))
    else:   # DenseBody's per-mesh, per-axis box of the vertices
        lo, hi = vertices.min(axis=1).astype(np.float64), vertices.max(axis=1).astype(np.float64)
    return np.array(lo), np.maximum(np.asarray(hi) - lo, 1e-12)


def process_chunk(model, template, options: JobOptions, rows: dict, first_row: int,
                  write_map, frame_maps: FrameMaps, bake=None, crop_image=None):
    """Maps and part records of one chunk of rows (from ``AnnotFile.rows``).

    ``write_map(relative_path, buffer)`` writes one file from a :class:`FrameMaps` buffer;
    ``bake(vertices (V, 3)) -> (S, S, 3)``, when given, replaces the lookup (``--engine
    blender``); ``crop_image(imagename, relative_path, left, top, side)``, with
    ``options.images``, writes the frame's crop (:func:`crop_box`) resized to the map's size;
    the body, its alignment and gt2d then move into the crop's pixels (y up), so image and map
    line up pixel for pixel. Returns (part records, meshes (k, V, 3) or None, joints (k, 14, 3) or None)
    with k the kept rows.
    """
    n = len(rows["valid"])
    part = np.zeros(n, PART_DTYPE)
    part["row"] = first_row + np.arange(n)
    part["kept"] = rows["valid"]
    keep = np.flatnonzero(rows["valid"])
    if not len(keep):
        return part, None, None
    verts = model.forward(rows["pose"][keep], rows["shape"][keep]).vertices   # float32
    lsp = model.regress(verts, "lsp") if (options.align == "image" or options.mesh) else None
    if options.align == "image":
        rot, scale, trans, centre, reflected = align_mod.align_to_image(
            lsp, rows["gt3d"][keep], rows["gt2d"][keep])
        verts = align_mod.apply_alignment(verts, rot, scale, trans, centre)
        lsp = align_mod.apply_alignment(lsp, rot, scale, trans, centre)
    else:
        k = len(keep)
        rot, scale = np.broadcast_to(np.eye(3), (k, 3, 3)), np.ones(k)
        trans, centre, reflected = np.zeros((k, 3)), np.zeros((k, 3)), np.zeros(k, bool)
    gt2d = rows["gt2d"][keep]
    crops = np.zeros((len(keep), 3), np.int64)
    if options.images:
        names = rows["imagename"]
        for j, r in enumerate(keep):
            crops[j] = crop_box(gt2d[j], rows["height"][r], options.crop_margin)
            crop_image(names[r], image_name(names[r]), *crops[j])
        zoom = options.size / crops[:, 2]
        # the crop's bottom-left corner in the y-up frame, then the resize
        corner = np.stack([crops[:, 0], rows["height"][keep] - crops[:, 1] - crops[:, 2],
                           np.zeros(len(keep))], axis=1).astype(np.float64)
        gt2d = (gt2d - corner[:, None, :2]) * zoom[:, None, None]
        if options.align == "image":
            scale, trans = scale * zoom, (trans - corner) * zoom[:, None]
            verts = ((verts - corner[:, None].astype(np.float32))
                     * zoom[:, None, None].astype(np.float32))
            lsp = (lsp - corner[:, None]) * zoom[:, None, None]
    offset, map_scale = encoding_of(options, verts)
    if options.encoding == "fixed":
        outside = np.any((verts < offset[:, None] - 1e-6)
                         | (verts > (offset + map_scale)[:, None] + 1e-6), axis=(1, 2))
        if outside.any():
            raise JobError(f"--value-range: rows {(first_row + keep[outside])[:5].tolist()} "
                           "lie outside it; widen it")
    densebody = options.layout == "densebody"
    names = rows["imagename"]
    for j, r in enumerate(keep):
        if bake is None:
            encoded = (verts[j] - offset[j].astype(np.float32)) / map_scale[j].astype(np.float32)
            buf = frame_maps.render(encoded[:, ::-1] if densebody else encoded)
        else:
            baked = bake(verts[j])
            enc = np.where(frame_maps.mask[..., None], (baked - offset[j]) / map_scale[j], 0.0)
            buf = frame_maps.from_map(enc[..., ::-1] if densebody else enc)
        if densebody:
            # DenseBody wrote uint8(map * 255) with OpenCV: truncated, x, y, z as B, G, R
            np.floor(buf[:, :3] * 255.0 + 1e-4, out=buf[:, :3])
            buf[:, :3] /= 255.0
        write_map(map_name(names[r], options), buf)
    part["gt2d"][keep] = gt2d
    part["crop"][keep] = crops
    part["gt3d"][keep] = rows["gt3d"][keep]
    part["map_offset"][keep] = offset
    part["map_scale"][keep] = map_scale
    part["align_rotation"][keep] = rot
    part["align_scale"][keep] = scale
    part["align_translation"][keep] = trans
    part["align_centre"][keep] = centre
    part["reflected"][keep] = reflected
    if not options.mesh:
        return part, None, None
    return part, verts.astype(np.float32), lsp.astype(np.float32)


def write_chunk(out, chunk: int, part, meshes=None, joints=None) -> None:
    """A chunk's files; the part file last, as it marks the chunk done."""
    if meshes is not None:
        save_npy(part_path(out, chunk, "mesh"), meshes)
        save_npy(part_path(out, chunk, "joints"), joints)
    save_npy(part_path(out, chunk, "chunk"), part)


def read_part(out, chunk: int):
    path = part_path(out, chunk)
    try:
        part = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    return part if part.dtype == PART_DTYPE else None


# ---- the annotation ------------------------------------------------------------------------
def merge(out, annot_file, options: JobOptions, chunks, producer: dict) -> dict:
    """``annot_convert.npy`` (and mesh.npy / joints.npy) from the parts of every chunk, in h5
    order, plus report.json. Raises JobError naming the missing chunks."""
    parts = {c: read_part(out, c) for c, _, _ in chunks}
    missing = [c for c, part in parts.items() if part is None]
    if missing:
        raise JobError(f"{out}: {len(missing)} of {len(chunks)} chunks are not done yet "
                       f"(first: rows {missing[0] * CHUNK}..); run the remaining shards first")
    cols = {k: [] for k in ("gt2d", "gt3d", "map_offset", "map_scale", "align_rotation",
                            "align_scale", "align_translation", "align_centre")
            + (("crop",) if options.images else ())}
    names, pose, shape, skipped, reflected = [], [], [], [], []
    kept_total = 0
    for c, a, b in chunks:
        part = parts[c]
        rows = annot_file.rows(a, b)
        keep = np.flatnonzero(part["kept"])
        for k, r in enumerate(part["row"]):
            if not part["kept"][k]:
                skipped.append({"row": int(r), "imagename": rows["imagename"][k],
                                "reason": SKIP_NONFINITE})
        for key in cols:
            cols[key].append(part[key][keep])
        names += [rows["imagename"][k] for k in keep]
        pose.append(rows["pose"][keep])
        shape.append(rows["shape"][keep])
        reflected += [int(part["row"][k]) for k in keep if part["reflected"][k]]
        kept_total += len(keep)
    data = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in cols.items()}
    data["gt2d"] = data["gt2d"].reshape(-1, 14, 2)
    data["gt3d"] = data["gt3d"].reshape(-1, 14, 3)
    data["pose"] = np.concatenate(pose).reshape(-1, 72)
    data["shape"] = np.concatenate(shape).reshape(-1, 10)
    data["imagename"] = np.array(names, dtype=str)
    data["mapname"] = np.array([map_name(n, options) for n in names], dtype=str)
    if options.images:
        data["image"] = np.array([image_name(n) for n in names], dtype=str)
    data["producer"] = json.dumps(producer, sort_keys=True)
    if options.mesh:
        for kind in ("mesh", "joints"):
            _concatenate_parts(out, kind, chunks, kept_total)
            data[kind] = f"{kind}.npy"
    save_npy(os.path.join(out, "annot_convert.npy"), np.array(data, dtype=object),
             allow_pickle=True)
    report = {"rows": int(chunks[-1][2]) if chunks else 0, "kept": kept_total,
              "skipped": len(skipped), "skipped_rows": skipped,
              "reflections_fixed": len(reflected), "reflected_rows": reflected[:1000],
              "options": options.to_json()}
    save_json(os.path.join(out, "report.json"), report)
    if options.mesh:
        for c, _, _ in chunks:
            for kind in ("mesh", "joints"):
                if os.path.exists(part_path(out, c, kind)):
                    os.remove(part_path(out, c, kind))
    return report


def _concatenate_parts(out, kind, chunks, total):
    """Chunk parts -> one .npy through a memory map (Human3.6M's meshes are 25 GB)."""
    final = os.path.join(out, f"{kind}.npy")
    if os.path.exists(final) and not os.path.exists(part_path(out, chunks[0][0], kind)):
        return   # merged before; the parts are gone
    first = None
    for c, _, _ in chunks:
        if os.path.exists(part_path(out, c, kind)):
            first = np.load(part_path(out, c, kind), mmap_mode="r")
            break
    tail = first.shape[1:] if first is not None else (0, 3)
    tmp = temporary_name(final)
    arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(total,) + tail)
    at = 0
    for c, _, _ in chunks:
        path = part_path(out, c, kind)
        if not os.path.exists(path):
            continue
        piece = np.load(path, mmap_mode="r")
        arr[at:at + len(piece)] = piece
        at += len(piece)
    if at != total:
        raise JobError(f"{out}: {kind} parts hold {at} rows, expected {total}")
    arr.flush()
    del arr
    os.replace(tmp, final)


def load_dataset(out) -> dict:
    """A job's annotation, read without unpickling anything but plain arrays and strings
    (the restricted loader); ``mesh`` / ``joints`` memory-mapped when present; the template."""
    from . import pickles
    from .uvmap import UVTemplate
    path = os.path.join(os.fspath(out), "annot_convert.npy")
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                  else np.lib.format.read_array_header_2_0)(fh)
        if not header[2].hasobject:
            raise JobError(f"{path}: expected the pickled dict np.save writes, found {header}")
        data = pickles.loads(fh.read(), path)
    if not isinstance(data, dict):
        raise JobError(f"{path}: expected a dict, found {type(data).__name__}")
    for kind in ("mesh", "joints"):
        if kind in data:
            data[kind] = np.load(os.path.join(out, str(data[kind])), mmap_mode="r")
    data["producer"] = json.loads(str(data["producer"]))
    tpl_path = os.path.join(out, "uv_template.npz")
    if os.path.exists(tpl_path):
        data["template"] = UVTemplate.load(tpl_path)
    return data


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
                raise JobError(f"{path}: no '{key}' (expected a dataset job's annot_convert.npy)")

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


# ---- one run at a time per shard --------------------------------------------------------------
class JobLock:
    """``OUT/.lock-K-of-N`` holding the running process's host and pid. A live holder makes a
    second run of the same shard refuse; a dead one (same host) is taken over."""

    def __init__(self, out, shard: int, count: int):
        self.path = os.path.join(out, f".lock-{shard}-of-{count}")
        self.held = False

    def acquire(self):
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    with open(self.path) as fh:
                        holder = json.load(fh)
                except (OSError, ValueError):
                    holder = {}
                if holder.get("host") == me["host"] and not _alive(holder.get("pid")):
                    try:
                        os.remove(self.path)   # stale: its process is gone
                    except FileNotFoundError:
                        pass
                    continue
                if not holder:
                    continue
                raise JobError(f"{self.path}: another run of this shard is working on this "
                               f"folder (host {holder.get('host')}, pid {holder.get('pid')}); "
                               "wait for it, or remove the lock if that run is gone")
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self.held = True
            return self
        raise JobError(f"{self.path}: could not take the lock")

    def release(self):
        if self.held:
            try:
                os.remove(self.path)
            except FileNotFoundError:
                pass
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:   # a zombie (killed, not yet reaped) is gone for our purposes
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True
