"""The dataset job: a Human3.6M-style annot.h5 -> one UV position map per image + annot_convert.npy.

    python blender_scripts/bake_dataset.py --annot annot.h5 --smpl MODEL
        (--template T.npz | --fbx SMPL.fbx) --out OUT [--size 256] [--format png8|png16|exr|npy]
        [--encoding bbox|fixed|float] [--align image|none] [--mesh] [--shard K/N]
        [--workers N] [--limit N] [--uv-layer NAME] [--layout densebody]
        [--engine lookup|blender] [--quiet]
    python blender_scripts/bake_dataset.py --merge OUT      # after the shards of a job array
    python blender_scripts/bake_dataset.py --demo OUT [--limit N]
    blender -b -P blender_scripts/bake_dataset.py -- (the same arguments)

Kill it at any moment and run the same command again: it goes on where it stopped, and OUT
ends byte for byte as an uninterrupted run leaves it (the *.log files aside). See
``densebody_addon.core.dataset`` for the folder's layout.
"""
import argparse
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from densebody_addon.cli_util import fail, script_argv  # noqa: E402

SCRIPT = os.path.abspath(__file__)
DEMO_FRAMES = 300


def _parser():
    p = argparse.ArgumentParser(prog="bake_dataset.py", description=__doc__.splitlines()[0])
    p.add_argument("--annot", help="annot.h5 (HMR's Human3.6M layout)")
    p.add_argument("--smpl", help="SMPL model file (.pkl / .npz); LSP joints need a cocoplus "
                   "regressor, as HMR's neutral_smpl_with_cocoplus_reg.pkl has")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--template", help="UV template .npz (uv_template.py)")
    src.add_argument("--fbx", help="the official SMPL FBX (or an OBJ / .blend): the template is "
                     "built from it and checked against --smpl")
    p.add_argument("--uv-layer", help="UV layer of the FBX's mesh (default: the active one)")
    p.add_argument("--out", help="output folder")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--format", default="png8", choices=["png8", "png16", "exr", "npy"])
    p.add_argument("--encoding", default="bbox", choices=["bbox", "fixed", "float"])
    p.add_argument("--value-range", type=float, nargs=6, metavar="V",
                   help="--encoding fixed: LO_X LO_Y LO_Z HI_X HI_Y HI_Z (default: from the "
                   "frame sizes with --align image, +-1.25 m with --align none)")
    p.add_argument("--align", default="image", choices=["image", "none"])
    p.add_argument("--mesh", action="store_true", help="also write mesh.npy and joints.npy")
    p.add_argument("--layout", default="default", choices=["default", "densebody"])
    p.add_argument("--images", help="folder of the frames (imagename relative to it): writes "
                   "OUT/images/<imagename>, DenseBody's square crop around the 2D joints "
                   "(--crop-margin px) resized to --size, with gt2d and the body moved into it")
    p.add_argument("--crop-margin", type=int, default=40)
    p.add_argument("--engine", default="lookup", choices=["lookup", "blender"])
    p.add_argument("--shard", help="K/N: this run's part of the frames (default: "
                   "SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT when set)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes (0: work in this process)")
    p.add_argument("--limit", type=int, help="only the first N rows")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--merge", metavar="OUT", help="write annot_convert.npy of a sharded job")
    p.add_argument("--demo", metavar="OUT", help="run on the built-in synthetic dataset")
    p.add_argument("--worker", metavar="OUT", help=argparse.SUPPRESS)
    p.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--worker-count", type=int, default=1, help=argparse.SUPPRESS)
    return p


def _has_bpy():
    try:
        import bpy  # noqa: F401
        return True
    except ImportError:
        return False


def _shard(args):
    text = args.shard
    if text is None and os.environ.get("SLURM_ARRAY_TASK_ID") is not None:
        count = os.environ.get("SLURM_ARRAY_TASK_COUNT")
        if count is None:
            fail("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not; pass --shard K/N")
        text = f"{os.environ['SLURM_ARRAY_TASK_ID']}/{count}"
    if text is None:
        return 0, 1
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        fail(f"--shard: expected K/N (e.g. 3/16), found {text!r}")
    if not 0 <= k < n:
        fail(f"--shard: expected K/N with 0 <= K < N, found {text!r}")
    return k, n


class _Log:
    """Progress to stderr (unless quiet) and to OUT/bake_dataset.log."""

    def __init__(self, out, quiet, name="bake_dataset.log"):
        self.quiet = quiet
        self.fh = open(os.path.join(out, name), "a", encoding="utf-8") if out else None

    def __call__(self, text, progress=False):
        if not self.quiet:
            end = "\r" if progress and sys.stderr.isatty() else "\n"
            print(text, file=sys.stderr, end=end, flush=True)
        if self.fh:
            self.fh.write(time.strftime("%H:%M:%S ") + text + "\n")
            self.fh.flush()


# ---- set-up: everything is checked before any work --------------------------------------------
def _load_inputs(args):
    """(annot, model, template, options, input info); bad input exits 2 naming the problem."""
    from densebody_addon.core import annot as annot_mod
    from densebody_addon.core import dataset, smpl
    from densebody_addon.core.uvmap import TemplateError, UVTemplate, file_sha256
    for name in ("annot", "smpl", "out"):
        if getattr(args, name) is None:
            fail(f"--{name} is required (see --help)")
    if args.template is None and args.fbx is None:
        fail("--template T.npz or --fbx SMPL.fbx is required")
    options = dataset.JobOptions(size=args.size, format=args.format, encoding=args.encoding,
                                 align=args.align, mesh=args.mesh, layout=args.layout,
                                 engine=args.engine, limit=args.limit,
                                 value_range=list(args.value_range) if args.value_range else None,
                                 images=os.path.abspath(args.images) if args.images else None,
                                 crop_margin=args.crop_margin)
    try:
        options.check()
    except dataset.JobError as exc:
        fail(str(exc))
    if options.limit is not None and options.limit < 1:
        fail(f"--limit: expected a positive number of rows, found {options.limit}")
    needs_bpy = (options.format != "npy" or options.engine == "blender" or args.fbx
                 or args.images)
    if args.images and not os.path.isdir(args.images):
        fail(f"--images {args.images}: no such folder")
    if needs_bpy and not _has_bpy():
        fail(f"--format {options.format}{' --fbx' if args.fbx else ''} needs Blender: run under "
             "`blender -b -P` or pip install bpy==5.0.1 (--format npy with --template needs none)")
    try:
        annot = annot_mod.open_annot(args.annot)
    except annot_mod.AnnotError as exc:
        fail(str(exc))
    try:
        model = smpl.load_model(args.smpl)
    except smpl.ModelFileError as exc:
        fail(str(exc))
    if options.align == "image" or options.mesh:
        try:
            model.regressor("lsp")
        except KeyError:
            fail(f"{args.smpl}: key 'cocoplus_regressor': expected the LSP joint regressor (as "
                 "HMR's neutral_smpl_with_cocoplus_reg.pkl has) for --align image / --mesh, "
                 "found none (use --align none, or HMR's model file)")
    try:
        if args.template:
            template = UVTemplate.load(args.template)
            source = {"template": file_sha256(args.template)}
        else:
            from densebody_addon.blender import scene, template as tpl_mod
            scene.reset_scene()
            template, _ = tpl_mod.template_from_file(args.fbx, args.smpl, uv_layer=args.uv_layer)
            source = {"fbx": file_sha256(args.fbx), "uv_layer": template.meta.get("uv_layer")}
    except (TemplateError, OSError, ValueError) as exc:
        fail(str(exc))
    try:
        import scipy.sparse  # noqa: F401
    except ImportError:
        fail("the dataset job needs scipy (pip install scipy, or apt install python3-scipy for "
             "Debian's blender)")
    if template.num_vertices != model.num_vertices:
        fail(f"{args.template or args.fbx}: the template has {template.num_vertices} vertices, "
             f"{args.smpl} has {model.num_vertices}: not the same body")
    if options.size not in template.lookups:
        if not _has_bpy():
            fail(f"{args.template}: no lookup table for size {options.size} (has: "
                 f"{sorted(template.lookups)}); add it with uv_template.py --size, or run under "
                 "Blender, which bakes it")
        from densebody_addon.blender import bake
        template.add_lookup(bake.bake_lookup(template, options.size, margin=4))
    template.lookups = {options.size: template.lookups[options.size]}
    if options.encoding == "fixed" and options.value_range is None:
        if options.align == "image":
            side = 0.0
            for a in range(0, len(annot), annot_mod.CHUNK):
                b = min(len(annot), a + annot_mod.CHUNK)
                r = annot.rows(a, b)
                sizes = np.maximum(r["height"], r["width"])[r["valid"]]
                side = max(side, float(sizes.max(initial=0)))
            options.value_range = [-0.25 * side, -0.25 * side, -0.75 * side,
                                   1.25 * side, 1.25 * side, 0.75 * side]
        else:
            options.value_range = [-1.25] * 3 + [1.25] * 3
    _check_names(annot, options)
    options.inputs = {"annot": file_sha256(args.annot), "model": file_sha256(args.smpl), **source}
    return annot, model, template, options


def _check_names(annot, options):
    """Every name decodes, names a frame (with --images) and is unique (two rows with one
    name would write one map file twice): before any work."""
    from densebody_addon.core import annot as annot_mod
    from densebody_addon.core import dataset
    from densebody_addon.core.annot import CHUNK
    seen = {}
    n = len(annot) if options.limit is None else min(len(annot), options.limit)
    for a in range(0, n, CHUNK):
        try:
            names = annot.names(a, min(n, a + CHUNK))
        except annot_mod.AnnotError as exc:
            fail(str(exc))
        for k, name in enumerate(names):
            if options.images and not os.path.isfile(os.path.join(options.images, name)):
                fail(f"{annot.path}: key 'imagename': row {a + k} names "
                     f"{os.path.join(options.images, name)}, which does not exist")
            key = dataset.map_name(name, options)
            if key in seen:
                fail(f"{annot.path}: key 'imagename': expected unique names, found {name!r} in "
                     f"rows {seen[key]} and {a + k}")
            seen[key] = a + k


def _job_file(args, options):
    from densebody_addon.core import dataset
    return {"job": options.to_json(), "annot": os.path.abspath(args.annot),
            "smpl": os.path.abspath(args.smpl), "format_version": dataset.JOB_FORMAT}


def _prepare_out(args, options, template):
    """job.json and uv_template.npz in OUT; a folder of another job is refused."""
    import json
    from densebody_addon.core.files import save_json
    out = args.out
    os.makedirs(os.path.join(out, "parts"), exist_ok=True)
    job = _job_file(args, options)
    path = os.path.join(out, "job.json")
    if os.path.exists(path):
        with open(path) as fh:
            try:
                old = json.load(fh)
            except ValueError:
                old = None
        if old is not None and old["job"] != job["job"]:
            diff = sorted(k for k in job["job"] if old["job"].get(k) != job["job"][k])
            fail(f"{path}: this folder holds another job (different {', '.join(diff)}); use "
                 "another --out, or delete the folder")
    save_json(path, job)
    tpl_path = os.path.join(out, "uv_template.npz")
    if not os.path.exists(tpl_path):
        template.meta.pop("path", None)
        template.save(tpl_path)
    return job


def _sweep_temporaries(out):
    """Temporary files of runs that are gone (killed before their rename)."""
    from densebody_addon.core.dataset import _alive
    for root, _, files in os.walk(out):
        for name in files:
            if name.startswith(".") and ".part" in name:
                try:
                    pid = int(name.split(".part")[0].rsplit(".", 1)[1])
                except (ValueError, IndexError):
                    continue
                if not _alive(pid):
                    try:
                        os.remove(os.path.join(root, name))
                    except FileNotFoundError:
                        pass


def _openblas_env():
    """Workers' environment: one BLAS thread each (one worker per core), and on a CPU whose
    AVX-512 NumPy 1.26's OpenBLAS does not detect, its SkylakeX kernels (2x, BENCHMARKS.md)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if "OPENBLAS_CORETYPE" in os.environ:
        return env
    try:
        with open("/proc/cpuinfo") as fh:
            avx512 = " avx512f " in fh.read(200000)
    except OSError:
        avx512 = False
    from densebody_addon.core.blas import core_name
    if avx512 and core_name() not in (None, "SkylakeX", "Cooperlake", "SapphireRapids"):
        env["OPENBLAS_CORETYPE"] = "SkylakeX"
    return env


# ---- work -------------------------------------------------------------------------------------
def _pending(out, chunks):
    """Chunks whose part file is not there or not readable (loads each: for start-up)."""
    from densebody_addon.core import dataset
    return [c for c in chunks if dataset.read_part(out, c[0]) is None]


def _rows_done(out, chunks):
    """Rows of the chunks whose part file is there (a directory listing: for progress)."""
    from densebody_addon.core import dataset
    try:
        names = set(os.listdir(os.path.join(out, "parts")))
    except FileNotFoundError:
        return 0
    return sum(b - a for c, a, b in chunks
               if os.path.basename(dataset.part_path(out, c)) in names)


def _writer(options, out):
    if options.format == "npy":        # no Blender needed
        from densebody_addon.core.files import save_npy

        class NpyWriter:
            def write(self, path, buffer):
                os.makedirs(os.path.dirname(path), exist_ok=True)
                save_npy(path, np.asarray(buffer, np.float32))

            def close(self):
                pass
        return NpyWriter()
    from densebody_addon.blender.images import MapWriter
    return MapWriter(options.size, options.format)


def _work(out, options, model, template, annot, chunks, stop_when_orphaned=None):
    """Process chunks in this process; returns frames written."""
    from densebody_addon.core import dataset
    writer = _writer(options, out)
    frame_maps = dataset.FrameMaps(template, options.size, image=options.format != "npy")
    bake = None
    if options.engine == "blender":
        from densebody_addon.blender import bake as bake_mod
        mask = template.mask(options.size)
        margin = template.lookup(options.size).margin

        def bake(vertices):
            baked, _ = bake_mod.bake_positions(template, vertices, options.size, margin)
            baked[~mask] = 0
            return baked
    crop = None
    if options.images:
        from densebody_addon.blender import images

        def crop(name, rel, left, top, side):
            images.crop_frame(os.path.join(options.images, name), os.path.join(out, rel),
                              int(left), int(top), int(side), options.size)
    done = 0
    try:
        for c, a, b in chunks:
            if stop_when_orphaned and stop_when_orphaned():
                return done
            rows = annot.rows(a, b)
            part, meshes, joints = dataset.process_chunk(
                model, template, options, rows, a,
                lambda rel, buf: writer.write(os.path.join(out, rel), buf), frame_maps, bake,
                crop)
            dataset.write_chunk(out, c, part, meshes, joints)
            done += int(part["kept"].sum())
    finally:
        writer.close()
    return done


def _load_job(out):
    """A job folder's job.json, options and annot.h5 (for workers and --merge)."""
    import json
    from densebody_addon.core import annot as annot_mod
    from densebody_addon.core import dataset
    path = os.path.join(out, "job.json")
    if not os.path.exists(path):
        fail(f"{path}: no such file: {out} is not a job folder")
    with open(path) as fh:
        job = json.load(fh)
    opts = {k: v for k, v in job["job"].items() if k != "format_version"}
    options = dataset.JobOptions(**opts)
    try:
        annot = annot_mod.open_annot(job["annot"])
    except annot_mod.AnnotError as exc:
        fail(str(exc))
    return job, options, annot


def _worker_main(args):
    out = args.worker
    from densebody_addon.core import smpl
    from densebody_addon.core.uvmap import UVTemplate
    job, options, annot = _load_job(out)
    _die_with_parent()
    parent = os.getppid()
    model = smpl.load_model(job["smpl"])
    template = UVTemplate.load(os.path.join(out, "uv_template.npz"))
    from densebody_addon.core import dataset
    k, n = _shard(args)
    # every worker strides over the shard's whole chunk list, then drops what is done: the
    # shares stay disjoint and complete however late a worker starts (striding over the
    # pending list instead let a late starter, which saw fewer chunks pending, skip some)
    mine = dataset.shard_of(dataset.chunks_of(len(annot), options.limit), k, n)
    mine = _pending(out, mine[args.worker_index::args.worker_count])
    _work(out, options, model, template, annot, mine, lambda: os.getppid() != parent)


def _die_with_parent():
    """Linux: the kernel kills this worker when its parent dies (kill -9 of the job)."""
    try:
        import ctypes
        import signal
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_command(out, shard, index, count):
    tail = ["--worker", out, "--shard", f"{shard[0]}/{shard[1]}", "--worker-index", str(index),
            "--worker-count", str(count)]
    argv = sys.argv
    if "-P" in argv and "--" in argv:   # inside the Blender binary: workers are Blenders too
        import bpy
        binary = bpy.app.binary_path or argv[0]
        return [binary, "-b", "--factory-startup", "-noaudio", "-P", SCRIPT, "--", *tail]
    return [sys.executable, SCRIPT, *tail]


def _run(args):
    from densebody_addon.core import dataset
    shard = _shard(args)
    annot, model, template, options = _load_inputs(args)   # exits 2 before OUT is made
    out = args.out
    os.makedirs(out, exist_ok=True)
    log = _Log(out, args.quiet)
    lock = dataset.JobLock(out, *shard)
    try:
        lock.acquire()
    except dataset.JobError as exc:
        fail(str(exc))
    try:
        _prepare_out(args, options, template)
        _sweep_temporaries(out)
        chunks = dataset.shard_of(dataset.chunks_of(len(annot), options.limit), *shard)
        pending = _pending(out, chunks)
        total = sum(b - a for _, a, b in chunks)
        left = sum(b - a for _, a, b in pending)
        log(f"{out}: rows {chunks[0][1] if chunks else 0}..{chunks[-1][2] if chunks else 0} "
            f"(shard {shard[0]}/{shard[1]}): {total} rows, {total - left} done before, "
            f"{left} to do; {options.size}x{options.size} {options.format}, "
            f"encoding {options.encoding}, align {options.align}")
        start = time.perf_counter()
        if pending:
            if args.workers <= 0:
                _work(out, options, model, template, annot, pending)
            else:
                _run_workers(out, shard, min(args.workers, len(pending)), chunks, total, left,
                             log)
        elapsed = time.perf_counter() - start
        if left:
            log(f"{left} rows in {elapsed:.1f} s: {left / max(elapsed, 1e-9):.0f} rows/s")
        if shard[1] == 1:
            report = dataset.merge(out, annot, options, dataset.chunks_of(len(annot),
                                                                           options.limit),
                                   _producer(options))
            _sweep_temporaries(out)
            log(f"{out}/annot_convert.npy: {report['kept']} frames, {report['skipped']} rows "
                f"skipped (report.json)")
        else:
            log(f"shard {shard[0]}/{shard[1]} done; when every shard is: "
                f"bake_dataset.py --merge {out}")
    finally:
        lock.release()


def _run_workers(out, shard, count, chunks, total, left, log):
    env = _openblas_env()
    procs = [subprocess.Popen(_worker_command(out, shard, i, count), env=env,
                              stdout=subprocess.DEVNULL) for i in range(count)]
    start = time.perf_counter()
    last = 0.0
    try:
        while True:
            codes = [p.poll() for p in procs]
            now = time.perf_counter()
            if any(c not in (None, 0) for c in codes):
                bad = next(c for c in codes if c not in (None, 0))
                for p in procs:
                    if p.poll() is None:
                        p.kill()
                print(f"error: a worker stopped with status {bad}; what is done is kept: run the "
                      "same command again to go on", file=sys.stderr)
                sys.exit(1)
            if all(c == 0 for c in codes) or now - last > 2.0:
                still = total - _rows_done(out, chunks)
                done = left - still
                rate = done / max(now - start, 1e-9)
                eta = still / rate if rate > 0 else float("inf")
                log(f"  {total - still}/{total} rows, {rate:.0f} rows/s, ETA "
                    f"{eta:.0f} s" if eta != float("inf") else
                    f"  {total - still}/{total} rows", progress=True)
                last = now
            if all(c == 0 for c in codes):
                return
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def _producer(options):
    """What made the annotation (no timestamps: the same job gives the same bytes)."""
    import densebody_addon
    version = ".".join(str(v) for v in densebody_addon.bl_info["version"])
    return {"tool": "densebody_addon bake_dataset", "version": version,
            "options": options.to_json()}


def _merge_main(args, log):
    from densebody_addon.core import dataset
    out = args.merge
    job, options, annot = _load_job(out)
    try:
        report = dataset.merge(out, annot, options, dataset.chunks_of(len(annot), options.limit),
                               _producer(options))
    except dataset.JobError as exc:
        fail(str(exc))
    _sweep_temporaries(out)
    log(f"{out}/annot_convert.npy: {report['kept']} frames, {report['skipped']} rows skipped")


def _demo_main(args, argv):
    """Synthetic model, FBX and annot.h5 under OUT/inputs (made once), then the real job."""
    if not _has_bpy():
        fail("--demo needs Blender: run under `blender -b -P` or pip install bpy==5.0.1")
    from densebody_addon.core import annot as annot_mod
    from densebody_addon.core import synthetic
    inputs = os.path.join(args.demo, "inputs")
    os.makedirs(inputs, exist_ok=True)
    model_path = os.path.join(inputs, "neutral_smpl_with_cocoplus_reg.pkl")
    fbx = os.path.join(inputs, "basicModel_m_lbs_10_207_0_v1.0.2.fbx")
    annot_path = os.path.join(inputs, "annot.h5")
    if not all(os.path.exists(p) for p in (model_path, fbx, annot_path)):
        from densebody_addon.blender import scene
        body = synthetic.make_body(seed=0)
        synthetic.write_hmr_pkl(body, model_path + ".part")
        os.replace(model_path + ".part", model_path)
        scene.write_synthetic_fbx(body, fbx + ".part.fbx")
        os.replace(fbx + ".part.fbx", fbx)
        annot_mod.write_annot(annot_path, synthetic.make_annot(body.model(), DEMO_FRAMES))
    rest = [a for a in argv if a != "--demo" and a != args.demo]
    run_args = _parser().parse_args(["--annot", annot_path, "--smpl", model_path, "--fbx", fbx,
                                     "--out", os.path.join(args.demo, "dataset"), *rest])
    return run_args


def main(argv=None):
    argv = script_argv(argv)
    args = _parser().parse_args(argv)
    if args.worker:
        _worker_main(args)
        return 0
    if args.merge:
        _merge_main(args, _Log(args.merge, args.quiet))
        return 0
    if args.demo:
        args = _demo_main(args, argv)
    if args.out is None:
        fail("--out is required (see --help)")
    _run(args)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted; run the same command again to go on", file=sys.stderr)
        sys.exit(130)
