"""The dataset job (``blender_scripts/bake_dataset.py``) as a child process the add-on can
watch: the command for the running program (a Blender binary or a Python with ``bpy``),
progress read from the job's own log lines, cancel, and the job's result.

The job resumes by itself (its OUT folder records what is done), so cancelling is a kill of
its whole process group and running it again goes on. Nothing here needs Blender.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

__all__ = ["JobProcess", "JobProgress", "job_script", "job_command"]

_PROGRESS = re.compile(r"^\s*(\d+)/(\d+) rows(?:, (\d+) rows/s, ETA (\d+) s)?")
_START = re.compile(r"(\d+) rows, (\d+) done before, (\d+) to do")
_RESULT = re.compile(r"annot_convert\.npy: (\d+) frames, (\d+) rows skipped")


def job_script() -> str | None:
    """bake_dataset.py beside the package (a source checkout or the extension's zip); None
    where it was not installed (a legacy install copies the package folder alone)."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = os.path.join(root, "blender_scripts", "bake_dataset.py")
    return path if os.path.isfile(path) else None


def job_command(args, blender_binary=None, script=None) -> list:
    """The command line of the job: under ``blender_binary -b -P`` when one is given (the
    running Blender), else this Python (which must import ``bpy`` for PNG/EXR output)."""
    script = script or job_script()
    if script is None:
        raise FileNotFoundError("bake_dataset.py is not installed beside the add-on (a legacy "
                                "install copies the package alone): install the extension zip "
                                "or run blender_scripts/bake_dataset.py from the repository")
    args = [str(a) for a in args]
    if blender_binary:
        return [blender_binary, "-b", "--factory-startup", "-noaudio", "-P", script, "--", *args]
    return [sys.executable, script, *args]


@dataclass
class JobProgress:
    """What the job has said so far."""
    done: int = 0
    total: int = 0
    rate: float | None = None        # rows/s
    eta: float | None = None         # seconds
    frames: int | None = None        # at the end: frames in annot_convert.npy
    skipped: int | None = None
    last_line: str = ""
    lines: list = field(default_factory=list)

    @property
    def fraction(self) -> float:
        return self.done / self.total if self.total else 0.0

    def status(self) -> str:
        if self.frames is not None:
            return f"done: {self.frames} frames, {self.skipped} rows skipped"
        if not self.total:
            return "starting..."
        text = f"{self.done}/{self.total} rows"
        if self.rate:
            text += f", {self.rate:.0f} rows/s"
        if self.eta is not None:
            text += f", ETA {self.eta:.0f} s"
        return text

    def read(self, line: str) -> None:
        line = line.rstrip("\r\n")
        if not line.strip():
            return
        self.last_line = line.strip()
        self.lines.append(self.last_line)
        m = _PROGRESS.match(line)
        if m:
            self.done, self.total = int(m.group(1)), int(m.group(2))
            if m.group(3) is not None:
                self.rate, self.eta = float(m.group(3)), float(m.group(4))
            return
        m = _START.search(line)
        if m:
            self.total, self.done = int(m.group(1)), int(m.group(2))
            return
        m = _RESULT.search(line)
        if m:
            self.frames, self.skipped = int(m.group(1)), int(m.group(2))
            self.done = self.total


class JobProcess:
    """The job running in its own process group; :meth:`poll` returns the exit code (None
    while it runs) and keeps :attr:`progress` up to date from its log lines."""

    def __init__(self, command, env=None):
        self.command = list(command)
        self.progress = JobProgress()
        self.started = time.monotonic()
        self._lines: list = []
        self._lock = threading.Lock()
        self.proc = subprocess.Popen(self.command, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, bufsize=1,
                                     start_new_session=True, env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        # the job ends progress lines with "\r" on a terminal, "\n" on a pipe
        for line in self.proc.stderr:
            with self._lock:
                self._lines.append(line)

    def poll(self):
        code = self.proc.poll()
        if code is not None:
            self._reader.join(timeout=5)
        with self._lock:
            lines, self._lines = self._lines, []
        for line in lines:
            self.progress.read(line)
        return code

    def error(self) -> str:
        """The job's last words (its one-line message on bad input)."""
        return self.progress.last_line

    def cancel(self, timeout=10.0) -> None:
        """Stop the job and its workers (the whole group); what is done stays done."""
        if self.proc.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(timeout=timeout)
                    break
                except subprocess.TimeoutExpired:
                    continue
        self.poll()
