"""The dataset job's conductor: check the inputs, hold the shard's lock, work through the
pending chunks (in this process or in worker processes), merge. Errors are raised, never
exits: :class:`JobError` for bad input (the entry point's status 2), :class:`JobFailed` when
the work broke off (status 1; what is done stays done)."""
from __future__ import annotations

import collections
import os
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field

from . import folder
from .events import Reporter
from .lock import JobLock
from .options import JobError, JobFailed, JobOptions, chunks_of, shard_of

__all__ = ["JobRequest", "JobFailed", "run", "merge_job", "work", "worker_main"]

LOG_NAME = "bake_dataset.log"


@dataclass
class JobRequest:
    annot: str = None
    smpl: str = None
    out: str = None
    template: str = None
    fbx: str = None
    uv_layer: str = None
    options: JobOptions = field(default_factory=JobOptions)
    shard: tuple = (0, 1)
    workers: int = 0                 # 0: work in this process
    quiet: bool = False
    events: object = None            # a text stream for the JSON events (see .events)
    blender_binary: str = None       # workers run under it (when the job runs in Blender)


def _lock_name(shard) -> str:
    return f"{shard[0]}-of-{shard[1]}"


def producer(options) -> dict:
    """What made the annotation (no timestamps: the same job gives the same bytes)."""
    from .. import bl_info
    return {"tool": "densebody_addon bake_dataset",
            "version": ".".join(str(v) for v in bl_info["version"]),
            "options": options.to_json()}


def run(request: JobRequest) -> dict:
    """One run of a job (or of one shard of it); returns the report (None for a shard)."""
    from .inputs import load_inputs
    inputs = load_inputs(request.annot, request.smpl, request.out, request.options,
                         request.template, request.fbx, request.uv_layer)
    out, options, shard = request.out, inputs.options, tuple(request.shard)
    try:
        folder.check_folder(out, inputs.record)       # another job's folder: left as it is
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        inputs.annot.close()
        raise JobError(f"{out}: cannot make the output folder ({exc.strerror})") from None
    except BaseException:
        inputs.annot.close()
        raise
    reporter = Reporter(os.path.join(out, LOG_NAME), request.quiet, request.events)
    lock = JobLock(out, _lock_name(shard))
    held = False
    try:
        lock.acquire()
        held = True
        tmp = folder.sweep(out, _lock_name(shard), lock.token)
        folder.prepare(out, inputs.record, inputs.template, tmp)
        all_chunks = chunks_of(len(inputs.annot), options.limit)
        chunks = shard_of(all_chunks, *shard)
        pending = folder.pending_chunks(out, chunks)
        total = sum(b - a for _, a, b in chunks)
        left = sum(b - a for _, a, b in pending)
        reporter.emit("start", out=out, rows=total, done=total - left, todo=left,
                      shard=list(shard), size=options.size, format=options.format,
                      encoding=options.encoding, align=options.align)
        start = time.perf_counter()
        if pending:
            if request.workers <= 0:
                inputs.ready()
                work(out, options, inputs.model, inputs.template, inputs.annot, pending, tmp,
                     stop=lambda: lock.lost)
            else:
                pool = _WorkerPool(out, shard, min(request.workers, len(pending)), reporter,
                                   request.blender_binary, lock, tmp)
                if _can_fork(options):
                    # workers forked from this process: what it loaded and checked is theirs
                    # as it stands (no second start-up, no re-reading, no re-checking)
                    ctx = _ForkContext(out, options, inputs.model, inputs.template,
                                       inputs.annot.path, chunks, pending, tmp, inputs.ready)
                    inputs.annot.close()                 # each worker opens its own
                    try:
                        pool.run(chunks, total, left, forked=ctx)
                    finally:
                        inputs.annot = _reopen(inputs.annot)
                else:
                    pool.run(chunks, total, left)
            if lock.lost:
                raise JobFailed(f"{lock.path}: another run took this shard over (this run was "
                                "judged gone); it goes on from what is done")
        rate = left / max(time.perf_counter() - start, 1e-9) if left else None
        if shard[1] > 1:
            reporter.emit("shard_done", out=out, shard=list(shard), rate=rate)
            return None
        missing = folder.pending_chunks(out, all_chunks)
        if missing:
            raise JobFailed(f"{out}: {len(missing)} chunks were not written (first: rows "
                            f"{missing[0][1]}..); run the same command again")
        report = folder.merge(out, inputs.annot, options, all_chunks, producer(options), tmp)
        reporter.emit("finished", out=out, frames=report["kept"], skipped=report["skipped"],
                      rate=rate)
        return report
    finally:
        if held:    # only the holder may touch its temporaries, before another can hold it
            shutil.rmtree(folder.tmp_dir(out, _lock_name(shard), lock.token), ignore_errors=True)
            lock.release()
        inputs.annot.close()
        reporter.close()


def merge_job(out, quiet=False, events=None) -> dict:
    """``--merge OUT``: the annotation of a job whose shards are all done."""
    from ..core import annot as annot_mod
    job, options = folder.load_job(out)
    folder.check_inputs(job, options)
    try:
        annot = annot_mod.open_annot(job["annot"])
    except annot_mod.AnnotError as exc:
        raise JobError(str(exc)) from None
    reporter = Reporter(os.path.join(out, LOG_NAME), quiet, events)
    lock = JobLock(out, "merge")
    held = False
    try:
        lock.acquire()
        held = True
        tmp = folder.sweep(out, "merge", lock.token)
        report = folder.merge(out, annot, options, chunks_of(len(annot), options.limit),
                              producer(options), tmp)
        reporter.emit("finished", out=out, frames=report["kept"], skipped=report["skipped"],
                      rate=None)
        return report
    finally:
        if held:
            shutil.rmtree(folder.tmp_dir(out, "merge", lock.token), ignore_errors=True)
            lock.release()
        annot.close()
        reporter.close()


def work(out, options, model, template, annot, chunks, tmp=None, stop=None,
         frame_maps=None) -> int:
    """Process ``chunks`` in this process; returns the frames written. ``stop()``, checked
    between chunks, ends the work early (orphaned worker, lost lock). ``frame_maps``: the
    FrameMaps made already (a forked worker's, its parent's)."""
    from ..core.blas import get_threads, set_threads
    from .frames import process_chunk
    from .writers import cycles_baker, frame_cropper, map_writer
    from .writers import frame_maps as make_frame_maps
    writer = map_writer(options, tmp, out)
    frame_maps = frame_maps if frame_maps is not None else make_frame_maps(options, template)
    bake = cycles_baker(options, template)
    crop = frame_cropper(options, out, tmp)
    done = 0
    # one BLAS thread wherever frames are computed: a product split over two threads rounds
    # otherwise than one on one, and a map's bytes must not depend on --workers or on the
    # cores of the node that resumes the job
    threads = get_threads()
    set_threads(1)
    try:
        for c, a, b in chunks:
            if stop is not None and stop():
                return done
            part, meshes, joints = process_chunk(
                model, template, options, _rows(annot, a, b), a,
                lambda rel, buf: writer.write(os.path.join(out, rel), buf), frame_maps, bake,
                crop)
            end_chunk = getattr(writer, "end_chunk", None)     # h5: the chunk's part file
            if end_chunk is not None:
                end_chunk(c, part["row"][part["kept"]])
            folder.write_chunk(out, c, part, meshes, joints, tmp)
            done += int(part["kept"].sum())
    finally:
        if threads:
            set_threads(threads)
        writer.close()
    return done


def _rows(annot, a, b) -> dict:
    """annot.h5's rows a:b; a chunk that cannot be read (a damaged block, storage gone since
    the start) ends the run in its one line, what is done kept."""
    from ..core.annot import AnnotError
    try:
        return annot.rows(a, b)
    except AnnotError as exc:
        raise JobFailed(f"{exc}; what is done is kept: mend the file and run the same command "
                        "again") from None


def worker_main(out, shard, index: int, count: int, tmp: str = None) -> None:
    """A worker: loads what the parent checked, strides over the shard's chunks, writes its
    temporaries in the run's folder ``tmp``."""
    _die_with_parent()              # first: a parent gone before this cannot be missed below
    parent = os.getppid()
    from ..core import annot as annot_mod, smpl
    from ..core.uvmap import UVTemplate
    job, options = folder.load_job(out)
    model = smpl.load_model(job["smpl"])
    template = UVTemplate.load(os.path.join(out, "uv_template.npz"))
    with annot_mod.open_annot(job["annot"]) as annot:
        # every worker strides over the shard's whole chunk list, then drops what is done: the
        # shares stay disjoint and complete however late a worker starts (striding over the
        # pending list instead let a late starter, which saw fewer chunks pending, skip some)
        mine = shard_of(chunks_of(len(annot), options.limit), *shard)[index::count]
        mine = folder.pending_chunks(out, mine)
        tmp = tmp or folder.tmp_dir(out, _lock_name(shard), f"worker{os.getpid()}")
        os.makedirs(tmp, exist_ok=True)
        work(out, options, model, template, annot, mine, tmp, stop=lambda: os.getppid() != parent)


def _die_with_parent():
    """Linux: the kernel kills this worker when its parent dies (kill -9 of the job)."""
    try:
        import ctypes
        import signal
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _can_fork(options) -> bool:
    """Whether the workers can be forked from this process: where the platform forks and
    their work needs no Blender (Blender's image API, bake and crops stay in processes of their
    own: bpy's state is not for a forked copy; the NumPy, scipy, h5py and fpng work is)."""
    from .writers import maps_need_bpy
    return (hasattr(os, "fork") and not maps_need_bpy(options) and not options.images
            and options.engine != "blender")


def _reopen(annot):
    from ..core import annot as annot_mod
    try:
        return annot_mod.open_annot(annot.path)
    except annot_mod.AnnotError as exc:
        raise JobFailed(f"{exc} (it was there when the job started)") from None


class _ForkContext:
    """What a forked worker takes from its parent as it is: the checked options, model and
    template, the FrameMaps (sparse matrices built once), the chunks still to do."""

    def __init__(self, out, options, model, template, annot_path, chunks, pending, tmp,
                 model_ready=None):
        import numpy as np
        from .writers import frame_maps
        self.out, self.options, self.model, self.template = out, options, model, template
        self.annot_path, self.chunks, self.tmp = annot_path, list(chunks), tmp
        self.pending = {c for c, _, _ in pending}
        self.frame_maps = frame_maps(options, template)   # while the model's buffers are made
        if model_ready is not None:
            model_ready()
        model.prepare(np.float32)           # the workers' float32 buffers, made once here
        self.parent = os.getpid()

    def main(self, index: int, count: int, err_fd: int) -> int:
        """The worker (in the child): the shard's chunks, strided as --worker does, less those
        done; its errors on ``err_fd`` (the parent's log), as a worker process says them."""
        import signal
        import sys
        import traceback
        os.dup2(err_fd, 2)
        os.close(err_fd)
        # a stream of its own: the parent's may have been held by one of its threads
        sys.stderr = open(2, "w", errors="replace", closefd=False, buffering=1)
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)     # the parent acts on Ctrl-C
            _die_with_parent()
            if os.getppid() != self.parent:                    # gone before the line above
                return 1
            from ..core import annot as annot_mod
            mine = [c for c in self.chunks[index::count] if c[0] in self.pending]
            with annot_mod.open_annot(self.annot_path) as annot:
                work(self.out, self.options, self.model, self.template, annot, mine, self.tmp,
                     stop=lambda: os.getppid() != self.parent, frame_maps=self.frame_maps)
            return 0
        except BaseException as exc:     # noqa: B902 - said on stderr, the status tells
            if not isinstance(exc, (JobError, JobFailed, KeyboardInterrupt)):
                traceback.print_exc()
            said = " ".join(str(exc).split())
            if not isinstance(exc, (JobError, JobFailed)):
                said = f"{type(exc).__name__}: {said}"
            print(f"error: {said}", file=sys.stderr)
            return 130 if isinstance(exc, KeyboardInterrupt) else 1


class _ForkedChild:
    """A forked worker with the part of Popen's interface the pool uses (poll, kill, wait,
    stderr as text lines)."""

    def __init__(self, ctx, index, count):
        import signal
        read_end, write_end = os.pipe()
        held = signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
        try:
            pid = os.fork()
        except BaseException:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
            os.close(read_end)
            os.close(write_end)
            raise
        if pid == 0:                     # the worker: never back into the parent's code
            code = 1
            try:
                os.close(read_end)
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                signal.pthread_sigmask(signal.SIG_SETMASK, held)
                code = ctx.main(index, count, write_end)
            finally:
                try:
                    import sys
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        os.close(write_end)
        self.pid, self.returncode = pid, None
        self.stderr = os.fdopen(read_end, "r", errors="replace")

    def poll(self):
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self):
        import signal
        if self.returncode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def wait(self):
        if self.returncode is None:
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode


class _WorkerPool:
    """Worker processes, one BLAS thread each: forked from this process (``forked``, see
    :func:`_can_fork`), else the entry point with ``--worker``; their stderr goes to the log;
    progress from the parts folder."""

    def __init__(self, out, shard, count, reporter, blender_binary, lock, tmp):
        self.out, self.shard, self.count, self.tmp = out, shard, count, tmp
        self.reporter, self.blender_binary, self.lock = reporter, blender_binary, lock
        self.tails = [collections.deque(maxlen=30) for _ in range(count)]

    def _command(self, index):
        from .command import entry_command
        return entry_command(["--worker", self.out, "--shard", f"{self.shard[0]}/{self.shard[1]}",
                              "--worker-index", index, "--worker-count", self.count,
                              "--worker-tmp", self.tmp],
                             self.blender_binary)

    def _drain(self, proc, tail):
        """A worker's output: to the log only (the parent says the one line that matters)."""
        for line in proc.stderr:
            line = line.rstrip("\n")
            tail.append(line)
            self.reporter.log_only(line)

    def run(self, chunks, total, left, forked=None):
        from ..core.blas import worker_environment
        procs, readers = [], []
        try:
            if forked is not None:       # all forked before the first reader thread starts
                for i in range(self.count):
                    procs.append(_ForkedChild(forked, i, self.count))
            else:
                env = worker_environment()
                for i in range(self.count):
                    procs.append(subprocess.Popen(self._command(i), env=env,
                                                  stdout=subprocess.DEVNULL,
                                                  stderr=subprocess.PIPE, text=True,
                                                  errors="replace"))
            for i, p in enumerate(procs):
                t = threading.Thread(target=self._drain, args=(p, self.tails[i]), daemon=True)
                t.start()
                readers.append(t)
            self._watch(procs, readers, chunks, total, left)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            for p in procs:
                p.wait()

    def _watch(self, procs, readers, chunks, total, left):
        start, last, last_done = time.perf_counter(), 0.0, total - left   # said at start
        while True:
            codes = [p.poll() for p in procs]
            now = time.perf_counter()
            bad = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if bad:
                i, code = bad[0]
                if code in (-2, 130):      # Ctrl-C reached a worker before it could ignore it
                    raise KeyboardInterrupt
                readers[i].join(timeout=2)
                said = next((t for t in reversed(self.tails[i]) if t.strip()), "").strip()
                said = said.removeprefix("error: ").split(" (the traceback above")[0]
                said = said.split("; what is done is kept")[0]     # said once, below
                raise JobFailed(f"a worker stopped with status {code}"
                                + (f" ({said})" if said else "")
                                + f"; what is done is kept: run the same command again to go on "
                                f"(the worker's output is in {os.path.join(self.out, LOG_NAME)})")
            if self.lock.lost:
                return
            finished = all(c == 0 for c in codes)
            if finished or now - last > 2.0:
                still = total - folder.rows_done(self.out, chunks)
                if total - still != last_done:        # a line when something moved
                    rate = (left - still) / max(now - start, 1e-9)
                    eta = still / rate if rate > 0 else None
                    self.reporter.emit("progress", done=total - still, total=total,
                                       rate=round(rate, 1) if rate > 0 else None,
                                       eta=round(eta, 1) if eta is not None else None)
                    last_done = total - still
                last = now
            if finished:
                return
            # a worker's stderr closes as it ends: wait on that, not a fixed nap, so the job
            # goes on (merge, exit) the moment its last worker is done
            alive = [r for r, c in zip(readers, codes) if c is None and r.is_alive()]
            if alive:
                alive[0].join(timeout=0.05)
            else:
                time.sleep(0.002)
