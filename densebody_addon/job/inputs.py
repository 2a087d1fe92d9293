"""A job's inputs, loaded and checked before any work: the annotation, the model, the UV
template (from a file, or built from the official FBX), the option values that depend on them,
and every image name. Any problem is one :class:`JobError` line naming the file and the key."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..core import annot as annot_mod
from ..core.files import file_sha256
from .folder import job_record
from .options import JobError, JobOptions, NameChecker
from .writers import has_bpy, import_bpy

__all__ = ["JobInputs", "load_inputs", "default_value_range"]


@dataclass
class JobInputs:
    annot: object            # core.annot.AnnotFile
    model: object            # core.smpl.SMPLModel
    template: object         # core.uvmap.UVTemplate, with the job's lookup only
    options: JobOptions
    record: dict             # what job.json holds
    model_buffers: object = None   # the thread making the model's float32 buffers

    def ready(self) -> None:
        """Wait for the model's buffers (:func:`_model_buffers`): before any LBS or fork."""
        if self.model_buffers is not None:
            self.model_buffers.join()
            self.model_buffers = None


def _needs_bpy(options, fbx) -> str:
    """What of the request needs Blender ('' if nothing)."""
    if fbx:
        return "--fbx"
    from .writers import maps_need_bpy
    if maps_need_bpy(options):
        return f"--format {options.format}"
    if options.engine == "blender":
        return "--engine blender"
    if options.images:
        return "--images"
    return ""


def default_value_range(annot, options) -> list:
    """--encoding fixed without --value-range: a box sure to hold every aligned body (image
    pixels from the largest frame side with --align image, +-1.25 m in the model frame)."""
    if options.align != "image":
        return [-1.25] * 3 + [1.25] * 3
    if options.images:     # the bodies are moved into their crops: 0..size pixels
        side = float(options.size)
        return [-0.25 * side, -0.25 * side, -0.75 * side, 1.25 * side, 1.25 * side, 0.75 * side]
    side = 0.0
    for a in range(0, len(annot), annot_mod.CHUNK):
        r = annot.rows(a, min(len(annot), a + annot_mod.CHUNK))
        sizes = np.maximum(r["height"], r["width"])[r["valid"]]
        side = max(side, float(sizes.max(initial=0)))
    return [-0.25 * side, -0.25 * side, -0.75 * side, 1.25 * side, 1.25 * side, 0.75 * side]


def _check_names(annot, options, out) -> None:
    checker = NameChecker(out, options, annot.path)
    n = len(annot) if options.limit is None else min(len(annot), options.limit)
    for a in range(0, n, annot_mod.CHUNK):
        for k, name in enumerate(annot.names(a, min(n, a + annot_mod.CHUNK))):
            checker.add(a + k, name)
            if options.images:
                from .options import normalise_name
                frame = os.path.join(options.images, normalise_name(name))
                if not os.path.isfile(frame):
                    raise JobError(f"{annot.path}: key 'imagename': row {a + k} names {frame}, "
                                   "which does not exist")


def _model_buffers(model):
    """The model's float32 LBS buffers made in a thread of their own while the template, the
    names and the output folder are checked and prepared (NumPy's casts let go of the GIL):
    a tenth of a second of every start-up hidden on two cores."""
    import threading
    thread = threading.Thread(target=model.prepare, args=(np.float32,), daemon=True,
                              name="job-model-buffers")
    thread.start()
    return thread


class _Hashes:
    """The input files' sha256 (job.json), in a thread of their own while the inputs load:
    file reads and hashlib let go of the GIL, so on two cores the hashes (50 MB for the
    model and a small annot.h5) cost the start-up nothing."""

    def __init__(self, paths):
        import threading
        self.paths, self.done = [os.fspath(p) for p in paths if p], {}
        self.thread = threading.Thread(target=self._run, name="job-input-hashes", daemon=True)
        self.thread.start()

    def _run(self):
        for path in self.paths:
            try:
                self.done[path] = file_sha256(path)
            except OSError as exc:      # said by the checks that open the file
                self.done[path] = exc

    def get(self, path) -> str:
        path = os.fspath(path)
        if path not in self.paths:
            return file_sha256(path)
        self.thread.join()
        if isinstance(self.done[path], OSError):
            raise self.done[path]
        return self.done[path]


def _template(template_path, fbx, smpl_path, uv_layer, options, hashes=None):
    from ..core.uvmap import TemplateError, UVTemplate
    try:
        if template_path:
            template = UVTemplate.load(template_path)
            source = {"template": (hashes.get if hashes else file_sha256)(template_path)}
        else:
            import_bpy()
            from ..blender import scene, template as tpl_mod
            scene.reset_scene()
            template, _ = tpl_mod.template_from_file(fbx, smpl_path, uv_layer=uv_layer)
            source = {"fbx": file_sha256(fbx), "uv_layer": template.meta.get("uv_layer")}
            if options.size not in template.lookups:
                from ..blender import bake
                template.add_lookup(bake.bake_lookup(template, options.size, margin=4))
    except (TemplateError, OSError, ValueError) as exc:
        raise JobError(str(exc)) from None
    return template, source


def _job_lookup(template, template_path, options) -> None:
    """Keep the lookup of the job's size only; a template without it is refused (it is
    added with uv_template.py, not quietly here: one rule for every command)."""
    if options.size not in template.lookups:
        raise JobError(f"{template_path}: no lookup table for size {options.size} (has: "
                       f"{sorted(template.lookups)}); add it with uv_template.py --template "
                       f"{template_path} --size {options.size}")
    template.lookups = {options.size: template.lookups[options.size]}


def load_inputs(annot_path, smpl_path, out, options: JobOptions, template_path=None,
                fbx=None, uv_layer=None) -> JobInputs:
    """Everything a run needs, checked; ``options`` gets its derived values (value range,
    input hashes). Raises JobError."""
    from ..core import smpl
    for flag, value in (("--annot", annot_path), ("--smpl", smpl_path), ("--out", out)):
        if value is None:
            raise JobError(f"{flag} is required (see --help)")
    if (template_path is None) == (fbx is None):
        raise JobError("one of --template T.npz or --fbx SMPL.fbx is required")
    options.check()
    if options.images and not os.path.isdir(options.images):
        raise JobError(f"--images {options.images}: no such folder")
    needs = _needs_bpy(options, fbx)
    if needs and not has_bpy():
        raise JobError(f"{needs} needs Blender: run under `blender -b -P` or pip install "
                       "bpy==5.0.1 (--format npy or h5 with --template needs none, nor png8 "
                       "where fpng is installed)")
    from .writers import encoder_of
    options.encoder = encoder_of(options)     # job.json: one encoder writes a folder
    hashes = _Hashes([p for p in (annot_path, smpl_path, template_path)
                      if p and os.path.isfile(p)])
    try:
        import scipy.sparse  # noqa: F401
    except ImportError:
        raise JobError("the dataset job needs scipy (pip install scipy, or apt install "
                       "python3-scipy for Debian's blender)") from None
    try:
        annot = annot_mod.open_annot(annot_path)
    except annot_mod.AnnotError as exc:
        raise JobError(str(exc)) from None
    try:
        try:
            model = smpl.load_model(smpl_path)
        except smpl.ModelFileError as exc:
            raise JobError(str(exc)) from None
        _check_model_for_rows(model, smpl_path, options)
        buffers = _model_buffers(model)
        template, source = _template(template_path, fbx, smpl_path, uv_layer, options, hashes)
        _check_template(template, model, template_path or fbx, smpl_path)
        _job_lookup(template, template_path, options)
        if options.encoding == "fixed" and options.value_range is None:
            options.value_range = default_value_range(annot, options)
        _check_names(annot, options, out)
    except annot_mod.AnnotError as exc:
        annot.close()
        raise JobError(str(exc)) from None
    except BaseException:
        annot.close()
        raise
    options.inputs = {"annot": hashes.get(annot_path), "model": hashes.get(smpl_path),
                      **source}
    return JobInputs(annot, model, template, options, job_record(options, annot_path, smpl_path),
                     buffers)


def _check_model_for_rows(model, smpl_path, options) -> None:
    """The model can pose annot.h5's rows: SMPL's 24 joints (pose (N, 72)), at least the 10
    betas of shape (N, 10), and for --align image / --mesh the LSP joints (the first 14 rows
    of HMR's cocoplus regressor)."""
    if model.num_joints != 24:
        raise JobError(f"{smpl_path}: key 'weights': expected SMPL's 24 joints (annot.h5's "
                       f"pose is (N, 72)), found {model.num_joints}")
    if model.num_betas < 10:
        raise JobError(f"{smpl_path}: key 'shapedirs': expected at least 10 shape directions "
                       f"(annot.h5's shape is (N, 10)), found {model.num_betas}")
    if options.align == "image" or options.mesh:
        try:
            lsp = model.regressor("lsp")
        except KeyError:
            raise JobError(f"{smpl_path}: key 'cocoplus_regressor': expected the LSP joint "
                           "regressor (as HMR's neutral_smpl_with_cocoplus_reg.pkl has) for "
                           "--align image / --mesh, found none (use --align none, or HMR's "
                           "model file)") from None
        if lsp.shape[0] != 14:
            raise JobError(f"{smpl_path}: key 'cocoplus_regressor': expected at least the 14 "
                           f"LSP joints' rows (HMR's has 19), found {lsp.shape[0]}")


def _check_template(template, model, template_name, model_name) -> None:
    """The template is of the model's body (same vertices, its triangles on the model's
    surface): another body's template would spread the maps across the wrong triangles."""
    from ..core.uvmap import TemplateError, check_template_fits_model
    try:
        check_template_fits_model(template, model, str(template_name), str(model_name))
    except TemplateError as exc:
        raise JobError(str(exc)) from None
