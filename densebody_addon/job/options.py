"""What a dataset job is asked to do: its options, its shard, and the names it writes.

Everything here is checked before any work, so a bad option or name ends the job with one
line (:class:`JobError`) and nothing written.
"""
from __future__ import annotations

import os
import posixpath
import string
from dataclasses import asdict, dataclass, field

__all__ = ["JobError", "JobOptions", "JOB_FORMAT", "FORMAT_EXT", "CHUNK", "chunks_of",
           "shard_of", "parse_shard", "map_name", "image_name", "normalise_name",
           "washed_folder", "uv_map_folder", "case_insensitive",
           "NameChecker"]

CHUNK = 64            # rows per chunk: one LBS batch, one part file, the unit of resume
JOB_FORMAT = "densebody-dataset-2"
FORMAT_EXT = {"png8": ".png", "png16": ".png", "exr": ".exr", "npy": ".npy",
              "h5": ".h5"}      # h5: one store, OUT/maps.h5 (job/store.py), no file per map
H5_DTYPES = ("uint8", "uint16", "float16", "float32")
ENCODINGS = ("bbox", "fixed", "float")
ALIGNS = ("image", "none")
LAYOUTS = ("default", "densebody")
ENGINES = ("lookup", "blender")
# the file system's limits (Linux: NAME_MAX, PATH_MAX), checked on the names the job writes
NAME_MAX = 255
PATH_MAX = 4096


class JobError(ValueError):
    """Bad input, options or job folder; the message names the file, key or option."""


class JobFailed(RuntimeError):
    """The work stopped before the end (a worker died, the lock was taken over)."""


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
    dataset_name: str = "human36m"     # --layout densebody: OUT/<name>_washed, <name>_UV_map_..
    uv_map_name: str = "smpl_fbx"      # .. _UV_map_<uv_map_name>, data_utils/<it>_template.*
    annotation: str = "h36m.pickle"    # OUT/<dataset_name>_washed/<annotation>
    densebody_frames: bool = False     # skip frames not larger than --size both ways (theirs)
    h5_dtype: str = None           # --format h5: the maps' dtype (default: by encoding)
    encoder: str = None            # what writes the maps' bytes (png8: fpng or Blender; h5)
    inputs: dict = field(default_factory=dict)   # name -> sha256 of annot, model, template

    @classmethod
    def from_json(cls, data, source: str) -> "JobOptions":
        """Options as job.json holds them; anything else is a JobError naming ``source``."""
        if not isinstance(data, dict):
            raise JobError(f"{source}: key 'job': expected the job's options (an object), "
                           f"found {type(data).__name__}")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known - {"format_version"})
        if unknown:
            raise JobError(f"{source}: key 'job': unknown options {unknown}")
        if data.get("format_version", JOB_FORMAT) != JOB_FORMAT:
            raise JobError(f"{source}: key 'format_version': expected {JOB_FORMAT!r}, found "
                           f"{data.get('format_version')!r}")
        if not isinstance(data.get("inputs", {}), dict) or not all(
                isinstance(v, (str, type(None))) for v in data.get("inputs", {}).values()):
            raise JobError(f"{source}: key 'inputs': expected the input hashes (an object of "
                           f"strings), found {data.get('inputs')!r:.60}")
        options = cls(**{k: v for k, v in data.items() if k in known})
        try:
            return options.check()
        except JobError as exc:
            raise JobError(f"{source}: {exc}") from None

    def check(self) -> "JobOptions":
        def choose(name, value, allowed):
            if value not in allowed:
                raise JobError(f"--{name}: expected one of {', '.join(allowed)}, found {value!r}")
        choose("format", self.format, tuple(FORMAT_EXT))
        choose("encoding", self.encoding, ENCODINGS)
        choose("align", self.align, ALIGNS)
        choose("layout", self.layout, LAYOUTS)
        choose("engine", self.engine, ENGINES)
        if self.encoding == "float" and self.format.startswith("png"):
            raise JobError("--encoding float needs --format exr or npy (PNG holds [0, 1])")
        if self.h5_dtype is not None:
            if self.format != "h5":
                raise JobError("--h5-dtype is the dtype of --format h5's maps")
            choose("h5-dtype", self.h5_dtype, H5_DTYPES)
            if self.encoding == "float" and self.h5_dtype.startswith("uint"):
                raise JobError(f"--h5-dtype {self.h5_dtype} holds levels of [0, 1]: it needs "
                               "--encoding bbox or fixed (or --h5-dtype float16 / float32)")
        if self.layout == "densebody" and (self.format, self.encoding) != ("png8", "bbox"):
            raise JobError("--layout densebody writes DenseBody's own maps: 8-bit PNG, per-mesh "
                           "box (--format png8 --encoding bbox)")
        for flag, value in (("dataset-name", self.dataset_name),
                            ("uv-map-name", self.uv_map_name), ("annotation", self.annotation)):
            if (not isinstance(value, str) or value in ("", ".", "..")
                    or any(ch in value for ch in "/\\\x00") or len(value.encode()) > 100):
                raise JobError(f"--{flag}: expected a plain file name (no '/', at most 100 "
                               f"bytes), found {value!r}")
        from ..core.posmap import MAX_SIZE       # what the template's and store's loaders take
        if not isinstance(self.size, int) or not 8 <= self.size <= MAX_SIZE:
            raise JobError(f"--size: expected 8..{MAX_SIZE}, found {self.size}")
        if self.limit is not None and (not isinstance(self.limit, int) or self.limit < 1):
            raise JobError(f"--limit: expected a positive number of rows, found {self.limit}")
        if not isinstance(self.crop_margin, int) or not 0 <= self.crop_margin <= 100000:
            raise JobError(f"--crop-margin: expected 0..100000 px, found {self.crop_margin}")
        if self.value_range is not None:
            import math
            vr = list(self.value_range)
            if len(vr) != 6 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                       for v in vr):
                raise JobError(f"--value-range: expected 6 finite numbers, found {vr}")
            if not all(vr[k + 3] > vr[k] for k in range(3)):
                raise JobError(f"--value-range: expected HI > LO on every axis, found {vr}")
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


def parse_shard(text, environ=None):
    """``K/N`` (``--shard``), else SLURM's array task id and count, else the whole job."""
    environ = os.environ if environ is None else environ
    if text is None and environ.get("SLURM_ARRAY_TASK_ID") is not None:
        count = environ.get("SLURM_ARRAY_TASK_COUNT")
        if count is None:
            raise JobError("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not; pass "
                           "--shard K/N")
        try:   # arrays may start anywhere and step (--array=1-32, 0-30:2): K counts tasks
            task, n = int(environ["SLURM_ARRAY_TASK_ID"]), int(count)
            first = int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
            step = int(environ.get("SLURM_ARRAY_TASK_STEP", 1))
            last = int(environ.get("SLURM_ARRAY_TASK_MAX", first + step * (n - 1)))
        except ValueError:
            raise JobError("SLURM_ARRAY_TASK_* are not numbers; pass --shard K/N") from None
        if step < 1 or (task - first) % step or first + step * (n - 1) != last:
            raise JobError(f"the SLURM array ({first}-{last}:{step}, {n} tasks) has gaps: pass "
                           "--shard K/N")
        text = f"{(task - first) // step}/{n}"
    if text is None:
        return 0, 1
    try:
        k, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise JobError(f"--shard: expected K/N (e.g. 3/16), found {text!r}") from None
    if not 0 <= k < n:
        raise JobError(f"--shard: expected K/N with 0 <= K < N, found {text!r}")
    return k, n


# ---- names ---------------------------------------------------------------------------------
def normalise_name(imagename: str) -> str:
    """An annotation's image name as a relative path: ``./x``, ``d//x`` and DenseBody's
    ``/x`` (its loader joins roots and names by concatenation) all name ``x``. Never an
    absolute path: nothing is written outside OUT."""
    return posixpath.normpath("/" + imagename).lstrip("/")


def washed_folder(options: JobOptions) -> str:
    """--layout densebody: the folder of the crops and the annotation (DenseBody's im_root)."""
    return f"{options.dataset_name}_washed"


def uv_map_folder(options: JobOptions) -> str:
    """--layout densebody: the folder of the maps (DenseBody's uv_root)."""
    return f"{options.dataset_name}_UV_map_{options.uv_map_name}"


def map_name(imagename: str, options: JobOptions) -> str:
    """A map's path relative to OUT: maps/ mirroring imagename (DenseBody: imagename itself,
    in its UV map folder)."""
    name = normalise_name(imagename)
    if options.layout == "densebody":
        return posixpath.join(uv_map_folder(options), name)
    return posixpath.join("maps", posixpath.splitext(name)[0] + FORMAT_EXT[options.format])


def image_name(imagename: str, options: JobOptions = None) -> str:
    """A crop's path relative to OUT: images/ (DenseBody: its washed folder) mirroring
    imagename."""
    densebody = options is not None and options.layout == "densebody"
    return posixpath.join(washed_folder(options) if densebody else "images",
                          normalise_name(imagename))


# the case folding every case-insensitive file system does alike: ASCII letters (beyond them
# they differ: NTFS's and APFS's tables are not Unicode's full folding, which makes 'strasse'
# of 'straße')
_ASCII_LOWER = str.maketrans(string.ascii_uppercase, string.ascii_lowercase)


def case_insensitive(folder) -> bool:
    """Whether the file system where ``folder`` is (or, not made yet, would be: its nearest
    existing ancestor) takes two names that differ only in case for one file, as macOS' and
    Windows' defaults, FAT and exFAT drives and ext4 casefold folders do: an existing name
    there looked up with its case swapped. Where no name tells (an empty drive), a file of
    its own is made there for the test and removed; where that cannot be made either, False
    (POSIX's rule: the job's own writes then fail with their own message)."""
    d = os.path.abspath(folder)
    while not os.path.isdir(d):
        if os.path.dirname(d) == d:
            return False
        d = os.path.dirname(d)
    try:
        with os.scandir(d) as entries:
            names = [e.name for _, e in zip(range(64), entries)]
    except OSError:
        names = []
    tries = [(d, name) for name in names]
    if not os.path.ismount(d):           # its own name, in its parent: the same file system
        tries.append((os.path.dirname(d), os.path.basename(d)))
    listed = set(names)
    for where, name in tries:
        swapped = name.swapcase()
        # ASCII letters only: every case-insensitive file system folds those alike
        if not name.isascii() or swapped == name or (where == d and swapped in listed):
            continue
        try:
            one = os.stat(os.path.join(where, name), follow_symlinks=False)
            other = os.stat(os.path.join(where, swapped), follow_symlinks=False)
        except FileNotFoundError:
            return False
        except OSError:
            continue
        return (one.st_dev, one.st_ino) == (other.st_dev, other.st_ino)
    probe = os.path.join(d, f".densebody-case-probe-{os.getpid()}-{os.urandom(4).hex()}")
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except OSError:
        return False
    try:
        return os.path.lexists(os.path.join(d, os.path.basename(probe).upper()))
    finally:
        os.remove(probe)


class NameChecker:
    """Image names checked one by one before any work: each must be usable as a file name
    under OUT (no NUL, components and paths within the file system's limits, not a folder
    of another name's file) and give a map (and crop) no other row's name gives: on a file
    system that does not tell case apart (:func:`case_insensitive`), ``a.jpg`` and ``A.jpg``
    would write one file, the second row's map over the first's."""

    def __init__(self, out: str, options: JobOptions, source: str, fold_case: bool = None):
        self.out, self.options, self.source = os.path.abspath(out), options, source
        self.fold_case = case_insensitive(self.out) if fold_case is None else bool(fold_case)
        self.files = {}         # relative path written (case-folded where case is not told) -> row
        self.folders = {}       # folder a written path needs (the same) -> row
        self.spelled = {}       # case folded: a folded path -> the path as its row spelled it

    def _fail(self, row, name, what):
        raise JobError(f"{self.source}: key 'imagename': row {row} {name!r}: {what}")

    def add(self, row: int, name: str) -> None:
        if "\x00" in name:
            self._fail(row, name, "a NUL byte in the name")
        norm = normalise_name(name)
        if not norm or norm == "." or name.endswith("/"):
            self._fail(row, name, "expected a file name, found a folder")
        if any(part == ".." for part in name.split("/")):
            self._fail(row, name, "expected a name below the image folder, found '..'")
        paths = [map_name(name, self.options)]
        if self.options.images:
            paths.append(image_name(name, self.options))
        for rel in paths:
            if self.options.layout == "densebody":
                taken = posixpath.join(washed_folder(self.options), self.options.annotation)
                if rel == taken or rel.startswith(taken + "/"):
                    self._fail(row, name, f"writes {rel}, where DenseBody's annotation goes "
                               "(--annotation)")
            for part in rel.split("/"):
                # the job writes temporaries as .<name>.<pid>.<host>.part: room for them
                if len(part.encode("utf-8")) > NAME_MAX - 40:
                    self._fail(row, name, f"a path component of {len(part.encode())} bytes "
                               f"(the file system allows {NAME_MAX}, less room for the job's "
                               "temporary names)")
            if len(os.path.join(self.out, rel).encode("utf-8")) > PATH_MAX - 64:
                self._fail(row, name, f"a path over {PATH_MAX - 64} bytes under {self.out}")
            key = rel.translate(_ASCII_LOWER) if self.fold_case else rel
            if key in self.files:
                if self.spelled.get(key, rel) != rel:
                    raise JobError(
                        f"{self.source}: key 'imagename': expected names that differ in more "
                        f"than case, found {self.spelled[key]!r} (row {self.files[key]}) and "
                        f"{rel!r} (row {row}): {self.out}'s file system does not tell them "
                        "apart, so one map would overwrite the other (write OUT on a "
                        "case-sensitive file system, or rename the images)")
                raise JobError(f"{self.source}: key 'imagename': expected unique names, found "
                               f"{name!r} in rows {self.files[key]} and {row} (both write {rel}; "
                               "names are compared as paths, with the format's extension)")
            if key in self.folders:
                self._fail(row, name, f"writes {rel}, a folder row {self.folders[key]} needs")
            parent = posixpath.dirname(key)
            while parent:
                if parent in self.files:
                    self._fail(row, name, f"needs the folder {parent}, a file row "
                               f"{self.files[parent]} writes")
                self.folders.setdefault(parent, row)
                parent = posixpath.dirname(parent)
            self.files[key] = row
            if self.fold_case:
                self.spelled[key] = rel
