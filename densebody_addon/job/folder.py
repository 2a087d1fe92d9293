"""A job's folder OUT: what is in it, what is done, and the annotation merged from its parts.

Layout::

    job.json             options and input hashes (a second run must match them)
    uv_template.npz      the template used, with its lookup at the job's size
    maps/<imagename>     one map per kept row (extension by format)
    images/<imagename>   (--images) the crop of each kept row's frame
    (--layout densebody: <dataset>_UV_map_<uv map>/<imagename> and <dataset>_washed/<imagename>
     instead, <dataset>_washed/<annotation> and data_utils/: see :mod:`.densebody_layout`)
    parts/chunk-NNNNNN.npy   per chunk of CHUNK rows: what the annotation needs (done marker)
    parts/mesh-NNNNNN.npy, parts/joints-NNNNNN.npy   (--mesh, until merged)
    parts/maps-NNNNNN.h5, maps.h5   (--format h5) the chunk's maps; the store over them
    annot_convert.npy    the annotation, once every chunk is done (np.load(...).item())
    mesh.npy, joints.npy (--mesh)   (N, V, 3) / (N, 14, 3) float32, aligned frame
    report.json          counts, skipped rows and why
    .lock-K-of-N, .lock-merge   who works on the folder (:mod:`.lock`)
    .tmp-K-of-N/, .tmp-merge/   that run's files before their rename
    *.log                progress and timings (the only files that differ between runs)

Chunks are fixed by row numbers (not by workers or shards), and a chunk's files depend only on
its rows, so an interrupted job resumes where it stopped and ends with the same bytes as an
uninterrupted one; shards of a job array split the chunks.
"""
from __future__ import annotations

import json
import os
import shutil

import numpy as np

from ..core.files import file_sha256, save_json, save_npy, temporary_name
from .frames import PART_DTYPE, SKIP_REASONS
from .options import CHUNK, JOB_FORMAT, JobError, JobOptions, image_name, map_name

__all__ = ["part_path", "write_chunk", "read_part", "pending_chunks", "rows_done", "tmp_dir",
           "sweep", "job_record", "prepare", "load_job", "merge"]


def part_path(out, chunk: int, kind: str = "chunk") -> str:
    return os.path.join(out, "parts", f"{kind}-{chunk:06d}.npy")


def tmp_dir(out, lock_name: str, token: str) -> str:
    """The folder the run holding the lock ``lock_name`` (its token) writes temporaries in:
    one a run, so a run taken over cannot empty its successor's."""
    return os.path.join(out, f".tmp-{lock_name}.{token}")


def sweep(out, lock_name: str, token: str) -> str:
    """Remove the temporary folders of earlier runs of this lock (call it holding the lock:
    those runs are gone) and make this run's; returns it."""
    mine = tmp_dir(out, lock_name, token)
    prefix = f".tmp-{lock_name}."
    for name in os.listdir(out):
        if name.startswith(prefix) and os.path.join(out, name) != mine:
            shutil.rmtree(os.path.join(out, name), ignore_errors=True)
    os.makedirs(mine, exist_ok=True)
    return mine


def write_chunk(out, chunk: int, part, meshes=None, joints=None, tmp=None) -> None:
    """A chunk's files; the part file last, as it marks the chunk done."""
    if meshes is not None:
        save_npy(part_path(out, chunk, "mesh"), meshes, tmp_dir=tmp)
        save_npy(part_path(out, chunk, "joints"), joints, tmp_dir=tmp)
    save_npy(part_path(out, chunk, "chunk"), part, tmp_dir=tmp)


def read_part(out, chunk: int, first: int = None, end: int = None):
    """A chunk's part records, or None unless the file loads, has the part layout and (when
    ``first`` / ``end`` are given) holds exactly rows first..end-1."""
    path = part_path(out, chunk)
    try:
        part = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        return None
    if part.dtype != PART_DTYPE or part.ndim != 1:
        return None
    if first is not None and not np.array_equal(part["row"], np.arange(first, end)):
        return None
    return part


def pending_chunks(out, chunks):
    """Chunks whose part file is not there or not readable (loads each: for start-up)."""
    return [c for c in chunks if read_part(out, *c) is None]


def rows_done(out, chunks) -> int:
    """Rows of the chunks whose part file is there (a directory listing: for progress)."""
    try:
        names = set(os.listdir(os.path.join(out, "parts")))
    except FileNotFoundError:
        return 0
    return sum(b - a for c, a, b in chunks if os.path.basename(part_path(out, c)) in names)


# ---- job.json ------------------------------------------------------------------------------
def job_record(options: JobOptions, annot_path, model_path) -> dict:
    return {"job": options.to_json(), "annot": os.path.abspath(annot_path),
            "smpl": os.path.abspath(model_path), "format_version": JOB_FORMAT}


def _read_job_json(path):
    try:
        with open(path, encoding="utf-8") as fh:
            job = json.load(fh)
    except (OSError, ValueError, RecursionError) as exc:     # RecursionError: [[[[...
        raise JobError(f"{path}: not a readable job.json ({exc})") from None
    if not isinstance(job, dict):
        raise JobError(f"{path}: expected the job's record (an object), found "
                       f"{type(job).__name__}")
    if job.get("format_version") != JOB_FORMAT:
        raise JobError(f"{path}: key 'format_version': expected {JOB_FORMAT!r}, found "
                       f"{job.get('format_version')!r}")
    for key in ("annot", "smpl"):
        if not isinstance(job.get(key), str):
            raise JobError(f"{path}: key '{key}': expected a file name, found {job.get(key)!r}")
    if not isinstance(job.get("job"), dict):
        raise JobError(f"{path}: key 'job': expected the job's options (an object), found "
                       f"{type(job.get('job')).__name__}")
    return job


def prepare(out, record: dict, template, tmp=None) -> None:
    """job.json and uv_template.npz in OUT (see :func:`check_folder`)."""
    check_folder(out, record)
    os.makedirs(os.path.join(out, "parts"), exist_ok=True)
    save_json(os.path.join(out, "job.json"), record, tmp_dir=tmp)
    # written every run, not only when missing: a uv_template.npz found in OUT may be another
    # template's (the same template gives the same bytes)
    template.meta.pop("path", None)
    template.save(os.path.join(out, "uv_template.npz"))


def check_folder(out, record: dict) -> None:
    """OUT is new, or this job's folder: a folder of another job (or with a job.json that is
    not one) is refused, before anything is written in it."""
    path = os.path.join(out, "job.json")
    if os.path.exists(path):
        try:
            old = _read_job_json(path)
        except JobError as exc:
            raise JobError(f"{exc}; use another --out, or delete the folder") from None
        # an option a job.json of an earlier version does not name is its default (None)
        diff = sorted(k for k in set(record["job"]) | set(old["job"])
                      if old["job"].get(k) != record["job"].get(k))
        if diff:
            if diff == ["encoder"]:
                raise JobError(f"{path}: this job's maps were written by "
                               f"{old['job'].get('encoder')}, and this Python writes them with "
                               f"{record['job']['encoder']}: run it where the first run ran (a "
                               "folder is written by one encoder), or use another --out")
            raise JobError(f"{path}: this folder holds another job (different "
                           f"{', '.join(diff)}); use another --out, or delete the folder")


def load_job(out):
    """(job.json's record, its options) of a job folder; JobError if it is not one."""
    path = os.path.join(out, "job.json")
    if not os.path.exists(path):
        raise JobError(f"{path}: no such file: {out} is not a job folder")
    job = _read_job_json(path)
    return job, JobOptions.from_json(job["job"], path)


def check_inputs(job: dict, options: JobOptions) -> None:
    """The annot.h5 and model file job.json names are still the ones the job ran on."""
    for key, name in (("annot", "annot"), ("smpl", "model")):
        path = job[key]
        if not os.path.isfile(path):
            raise JobError(f"{path}: no such file (the job's {name}, job.json key '{key}')")
        want = options.inputs.get(name)
        if want is not None and file_sha256(path) != want:
            raise JobError(f"{path}: changed since the job ran on it (sha256 differs from "
                           f"job.json's); run the job again into another --out")


# ---- the annotation ------------------------------------------------------------------------
def merge(out, annot_file, options: JobOptions, chunks, producer: dict, tmp=None) -> dict:
    """``annot_convert.npy`` (and mesh.npy / joints.npy) from the parts of every chunk, in h5
    order, plus report.json. Raises JobError naming the missing chunks."""
    parts = {c: read_part(out, c, a, b) for c, a, b in chunks}
    missing = [c for c, part in parts.items() if part is None]
    if missing:
        raise JobError(f"{out}: {len(missing)} of {len(chunks)} chunks are not done yet "
                       f"(first: rows {missing[0] * CHUNK}..): run the shards that hold them "
                       "first")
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
                                "reason": SKIP_REASONS.get(int(part["skip"][k]), "unknown")})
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
        data["image"] = np.array([image_name(n, options) for n in names], dtype=str)
    data["producer"] = json.dumps(producer, sort_keys=True)
    if options.format == "h5":   # the maps: OUT/maps.h5 over the parts, map k at row k
        from .store import STORE_NAME, write_store
        data["mapname"] = np.full(len(names), STORE_NAME)
        data["map_index"] = np.arange(len(names), dtype=np.int64)
        write_store(out, data, options, [(c, parts[c]["row"][parts[c]["kept"]])
                                         for c, _, _ in chunks], tmp)
    if options.mesh:
        for kind in ("mesh", "joints"):
            _concatenate_parts(out, kind, chunks, kept_total, tmp)
            data[kind] = f"{kind}.npy"
    save_npy(os.path.join(out, "annot_convert.npy"), np.array(data, dtype=object),
             allow_pickle=True, tmp_dir=tmp)
    report = {"rows": int(chunks[-1][2]) if chunks else 0, "kept": kept_total,
              "skipped": len(skipped), "skipped_rows": skipped,
              "reflections_fixed": len(reflected), "reflected_rows": reflected[:1000],
              "options": options.to_json()}
    save_json(os.path.join(out, "report.json"), report, tmp_dir=tmp)
    if options.layout == "densebody":   # its annotation pickle and template files
        from .densebody_layout import write_tree
        write_tree(out, data, options, tmp)
    if options.mesh:
        for c, _, _ in chunks:
            for kind in ("mesh", "joints"):
                if os.path.exists(part_path(out, c, kind)):
                    os.remove(part_path(out, c, kind))
    return report


def _concatenate_parts(out, kind, chunks, total, tmp=None):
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
    tmp_path = temporary_name(final, tmp)
    arr = np.lib.format.open_memmap(tmp_path, mode="w+", dtype=np.float32,
                                    shape=(total,) + tail)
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
    os.replace(tmp_path, final)
