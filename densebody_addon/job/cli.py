"""The dataset job's command line (``bake_dataset.py``, ``python -m densebody_addon.job``,
``blender -b -P densebody_addon/job/__main__.py --``): arguments -> a :class:`JobRequest`, the
run, and one line and an exit status for every way it can end.

Exit status: 0 done; 2 bad input (nothing written); 1 the work broke off (what is done stays
done: run the same command again); 130 interrupted (Ctrl-C; the same).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys

from .options import JobError, JobFailed, JobOptions, parse_shard

__all__ = ["main", "exit_process", "parser", "request_from_args", "EXIT_BAD_INPUT", "EXIT_FAILED",
           "EXIT_INTERRUPTED"]

EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 2, 1, 130
DEMO_FRAMES = 300

USAGE = """\
  bake_dataset.py --annot annot.h5 --smpl MODEL (--template T.npz | --fbx SMPL.fbx) --out OUT
      [--size 256] [--format png8|png16|exr|npy|h5] [--encoding bbox|fixed|float]
      [--align image|none] [--mesh] [--images DIR] [--shard K/N] [--workers N] [--limit N]
      [--layout densebody [--dataset-name N] [--uv-map-name M] [--annotation F.pickle]]
      [--densebody-frames]
  bake_dataset.py --merge OUT       # after the shards of a job array
  bake_dataset.py --demo OUT        # the built-in synthetic dataset
  blender -b --python-exit-code 1 -P blender_scripts/bake_dataset.py -- (the same arguments)"""


class _Parser(argparse.ArgumentParser):
    """argparse with the job's one-line endings: a usage error is one line (the usage is
    --help's), and option values may be negative numbers in any spelling (``-1e3``, which
    argparse would take for an option)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse's own pattern knows -5 and -.5, not -1e3 or -5.
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"error: {message} (see --help)\n")


def parser():
    p = _Parser(prog="bake_dataset.py", usage=USAGE,
                                description="The dataset job: a Human3.6M-style annot.h5 -> "
                                "one UV position map per image + annot_convert.npy.")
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
    p.add_argument("--format", default="png8", choices=["png8", "png16", "exr", "npy", "h5"],
                   help="h5: the maps as arrays in OUT/maps.h5 (HDF5), no file per map")
    p.add_argument("--h5-dtype", choices=["uint8", "uint16", "float16", "float32"],
                   help="--format h5: the maps' dtype (default uint8, float32 with --encoding "
                   "float)")
    p.add_argument("--encoding", default="bbox", choices=["bbox", "fixed", "float"])
    p.add_argument("--value-range", type=float, nargs=6, metavar="V",
                   help="--encoding fixed: LO_X LO_Y LO_Z HI_X HI_Y HI_Z (default: from the "
                   "frame sizes with --align image, +-1.25 m with --align none)")
    p.add_argument("--align", default="image", choices=["image", "none"])
    p.add_argument("--mesh", action="store_true", help="also write mesh.npy and joints.npy")
    p.add_argument("--layout", default="default", choices=["default", "densebody"],
                   help="densebody: DenseBody's own tree, OUT/<dataset>_washed/ (crops, "
                   "annotation pickle), OUT/<dataset>_UV_map_<uv map>/ (maps), OUT/data_utils/ "
                   "(its template files)")
    p.add_argument("--dataset-name", help="--layout densebody: DenseBody's dataset_name "
                   "(default human36m)")
    p.add_argument("--uv-map-name", help="--layout densebody: DenseBody's uv_map (default "
                   "smpl_fbx, one of its train.py's choices)")
    p.add_argument("--annotation", help="--layout densebody: the annotation pickle's file name "
                   "(default h36m.pickle)")
    p.add_argument("--densebody-frames", action="store_true", help="skip the frames not "
                   "larger than --size in both dimensions (DenseBody's washing rule)")
    p.add_argument("--images", help="folder of the frames (imagename relative to it): writes "
                   "OUT/images/<imagename>, DenseBody's square crop around the 2D joints "
                   "(--crop-margin px) resized to --size, with gt2d and the body moved into it")
    p.add_argument("--crop-margin", type=int, default=40)
    p.add_argument("--engine", default="lookup", choices=["lookup", "blender"])
    p.add_argument("--shard", help="K/N: this run's part of the frames (default: "
                   "SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT when set)")
    p.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)) or 1,
                   help="worker processes (0: work in this process)")
    p.add_argument("--limit", type=int, help="only the first N rows")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--events-fd", type=int, help="write the progress events (JSON lines) to "
                   "this inherited file descriptor")
    p.add_argument("--events", metavar="FILE", help="append the progress events to FILE")
    p.add_argument("--merge", metavar="OUT", help="write annot_convert.npy of a sharded job")
    p.add_argument("--demo", metavar="OUT", help="run on the built-in synthetic dataset")
    p.add_argument("--worker", metavar="OUT", help=argparse.SUPPRESS)
    p.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--worker-count", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--worker-tmp", help=argparse.SUPPRESS)
    return p


def request_from_args(args, events=None):
    from .command import blender_binary_running
    from .runner import JobRequest
    named = {k: v for k, v in (("dataset_name", args.dataset_name),
                               ("uv_map_name", args.uv_map_name),
                               ("annotation", args.annotation)) if v is not None}
    if named and args.layout != "densebody":
        raise JobError(f"--{next(iter(named)).replace('_', '-')} names DenseBody's tree: it "
                       "needs --layout densebody")
    options = JobOptions(size=args.size, format=args.format, encoding=args.encoding,
                         align=args.align, mesh=args.mesh, layout=args.layout,
                         engine=args.engine, limit=args.limit,
                         value_range=list(args.value_range) if args.value_range else None,
                         images=os.path.abspath(args.images) if args.images else None,
                         crop_margin=args.crop_margin, densebody_frames=args.densebody_frames,
                         h5_dtype=args.h5_dtype,
                         **named)
    return JobRequest(annot=args.annot, smpl=args.smpl, out=args.out, template=args.template,
                      fbx=args.fbx, uv_layer=args.uv_layer, options=options,
                      shard=parse_shard(args.shard), workers=args.workers, quiet=args.quiet,
                      events=events, blender_binary=blender_binary_running())


@contextlib.contextmanager
def quiet_stdout():
    """Blender's own prints (bake and exporter reports) kept off the terminal."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _demo_inputs(out):
    """Synthetic model, FBX and annot.h5 under OUT/inputs (made once)."""
    from ..core import annot as annot_mod, synthetic
    from .writers import has_bpy, import_bpy
    if not has_bpy():
        raise JobError("--demo needs Blender: run under `blender -b -P` or pip install "
                       "bpy==5.0.1")
    inputs = os.path.join(out, "inputs")
    os.makedirs(inputs, exist_ok=True)
    paths = {"smpl": os.path.join(inputs, "neutral_smpl_with_cocoplus_reg.pkl"),
             "fbx": os.path.join(inputs, "basicModel_m_lbs_10_207_0_v1.0.2.fbx"),
             "annot": os.path.join(inputs, "annot.h5")}
    if not all(os.path.exists(p) for p in paths.values()):
        import_bpy()
        from ..blender import scene
        body = synthetic.make_body(seed=0)
        synthetic.write_hmr_pkl(body, paths["smpl"] + ".part")
        os.replace(paths["smpl"] + ".part", paths["smpl"])
        with quiet_stdout():
            scene.write_synthetic_fbx(body, paths["fbx"] + ".part.fbx")
        os.replace(paths["fbx"] + ".part.fbx", paths["fbx"])
        annot_mod.write_annot(paths["annot"], synthetic.make_annot(body.model(), DEMO_FRAMES))
    return paths


def _run(argv) -> int:
    from . import events as events_mod, runner
    args = parser().parse_args(argv)
    if args.worker:
        runner.worker_main(args.worker, parse_shard(args.shard), args.worker_index,
                           args.worker_count, args.worker_tmp)
        return 0
    events = events_mod.open_events(args.events_fd, args.events)
    try:
        if args.merge:
            runner.merge_job(args.merge, args.quiet, events)
            return 0
        if args.demo:
            paths = _demo_inputs(args.demo)
            args.annot, args.smpl, args.fbx = paths["annot"], paths["smpl"], paths["fbx"]
            args.template, args.out = None, os.path.join(args.demo, "dataset")
        request = request_from_args(args, events)
        with quiet_stdout():
            runner.run(request)
        return 0
    except BaseException as exc:
        # every ending is an event, with the status that follows, and a line of the log
        status, line = ending(exc)
        out = args.merge or args.out or (args.demo and os.path.join(args.demo, "dataset"))
        # the log of a job folder a run of this job made (a refused run leaves others' be)
        log = os.path.join(out, "bake_dataset.log") if out else None
        log = log if log and os.path.isfile(log) else None
        reporter = events_mod.Reporter(log, quiet=True, events=events)
        reporter.emit("error", message=line, status=status)
        reporter.close()
        raise
    finally:
        events_mod.close_events(events)


def ending(exc: BaseException):
    """(exit status, the one line) for an exception that ends the job. It imports nothing:
    the exception may be a Ctrl-C that broke off an import, and what that import left half
    made fails when imported again (NumPy's C core: "cannot load module more than once")."""
    if isinstance(exc, JobError):
        return EXIT_BAD_INPUT, str(exc)
    if isinstance(exc, JobFailed):
        return EXIT_FAILED, str(exc)
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted; run the same command again to go on"
    if isinstance(exc, SystemExit):
        return (exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT), str(exc.code or "")
    if isinstance(exc, OSError):    # a full disk, a folder turned read-only, a lost mount
        where = f"{exc.filename}: " if exc.filename else ""
        said = " ".join(str(exc.strerror or exc).split())    # HDF5's carry a ctime() newline
        return EXIT_FAILED, (f"{where}{said}; what is done is kept: mend that and run the same "
                             "command again")
    said = " ".join(str(exc).split())
    return EXIT_FAILED, (f"{type(exc).__name__}: {said} (the traceback above; what is done is "
                         "kept: run the same command again to go on)")


def main(argv=None) -> int:
    """Run the job's command line; returns the exit status (one line on stderr unless 0)."""
    from ..cli_util import script_argv
    argv = script_argv(argv)
    # a worker leaves Ctrl-C to its parent, which stops the workers; the parent acts on it
    signal.signal(signal.SIGINT, signal.SIG_IGN if "--worker" in argv
                  else signal.default_int_handler)
    try:
        # the job's own modules, NumPy among them, imported while the entry point still holds
        # Ctrl-C back: the ending's code needs them whole
        from . import events, runner  # noqa: F401
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])   # a held Ctrl-C: here
        return _run(argv)
    except SystemExit:
        raise                      # argparse's usage errors: its own line and status 2
    except BaseException as exc:
        status, line = ending(exc)
        if status == EXIT_FAILED and not isinstance(exc, (OSError, JobFailed)):
            import traceback
            traceback.print_exc()  # a bug, or a failure no check foresaw
        print(line if status == EXIT_INTERRUPTED else f"error: {line}", file=sys.stderr)
        return status


def exit_process(status: int):
    """End the job's own process with ``status`` (the entry points' last line). Outside
    Blender the interpreter's teardown is skipped, the standard streams flushed first: freeing
    NumPy's, scipy's and h5py's modules is a tenth of a second of every command on this kind
    of machine, and the job has closed each of its files before :func:`main` returns (nothing
    of it waits for ``atexit``). Under Blender, ``sys.exit``: Blender ends itself."""
    if "bpy" in sys.modules:
        sys.exit(status)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):   # closed or gone: nothing to keep
            pass
    os._exit(status)
