"""One run at a time per shard of a job folder, on one machine or across a cluster.

``OUT/.lock-<name>`` holds its holder's identity (host, PID namespace, pid, a random token and,
under SLURM, the array job, task and restart count). The holder refreshes the file's mtime
every few seconds (a lease). Another run may take the lock over when its holder is known to
be gone:

- same host, boot and PID namespace, and the pid is not alive (or a zombie); a holder that
  is alive there is never taken over, however old its lease (a suspended job, a laptop that
  slept: it goes on when it wakes);
- same host, another boot (``/proc/sys/kernel/random/boot_id``): the machine restarted;
- the same SLURM array job and task with a higher restart count (SLURM re-queued the task,
  often on another node: the earlier attempt is dead);
- the lease ran out: not refreshed for ``lease`` seconds, whatever the host (a node that died);
- the file cannot be read (a kill between create and write, a full disk) and is older than
  ``grace`` seconds.

Taking over renames the stale file away first, so two runs that both judge it stale cannot
both hold the lock.
"""
from __future__ import annotations

import json
import os
import secrets
import socket
import threading
import time

from .options import JobError

__all__ = ["JobLock", "LEASE", "HEARTBEAT", "alive", "pid_namespace"]

LEASE = 60.0       # seconds without a refresh after which a lock is stale on any host
HEARTBEAT = 5.0    # seconds between refreshes
GRACE = 10.0       # seconds an unreadable lock file is given (its writer may be mid-write)


def pid_namespace() -> str:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            return fh.read().strip()
    except OSError:
        return ""


def _slurm(environ) -> dict:
    keys = {"slurm_job": "SLURM_ARRAY_JOB_ID", "slurm_task": "SLURM_ARRAY_TASK_ID",
            "slurm_restart": "SLURM_RESTART_COUNT"}
    return {k: environ[v] for k, v in keys.items() if environ.get(v) is not None}


def alive(pid) -> bool:
    """Whether ``pid`` is a live process of this PID namespace (a zombie is not)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


class JobLock:
    """The lock ``OUT/.lock-<name>`` (``name``: ``K-of-N`` for a shard, ``merge``).

    ``host``, ``environ``, ``lease``, ``heartbeat``: the holder's identity and timings
    (defaults: this machine, os.environ, :data:`LEASE`, :data:`HEARTBEAT`), settable for
    tests of other hosts. :attr:`lost` turns true if another run took the lock over (this
    run was judged dead: suspended past its lease); the holder should stop.
    """

    def __init__(self, out, name: str, host=None, environ=None, lease=LEASE,
                 heartbeat=HEARTBEAT, grace=GRACE):
        self.path = os.path.join(os.fspath(out), f".lock-{name}")
        self.host = host or socket.gethostname()
        self.environ = os.environ if environ is None else environ
        self.lease, self.heartbeat, self.grace = float(lease), float(heartbeat), float(grace)
        self.held = False
        self.lost = False
        self.token = None
        self._stop = threading.Event()
        self._thread = None

    # ---- judging a holder ------------------------------------------------------------------
    def _me(self) -> dict:
        return {"host": self.host, "boot": boot_id(), "pid_ns": pid_namespace(),
                "pid": os.getpid(), "token": self.token, **_slurm(self.environ)}

    def _why_stale(self, holder, age: float):
        """Why the lock ``holder`` (its JSON, None if unreadable) is gone, or None."""
        if holder is None:
            return "unreadable" if age > self.grace else None
        me = self._me()
        if holder.get("host") == me["host"] and holder.get("boot", "") == me["boot"] \
                and holder.get("pid_ns", "") == me["pid_ns"]:
            # here a pid says it all: alive, it holds the lock whatever its lease
            return None if alive(holder.get("pid")) else "its process is gone"
        if holder.get("host") == me["host"] and holder.get("boot") and me["boot"] \
                and holder.get("boot") != me["boot"]:
            return "the machine restarted since"
        if age > self.lease:
            return f"not refreshed for {age:.0f} s"
        same_task = all(holder.get(k) is not None and holder.get(k) == me.get(k)
                        for k in ("slurm_job", "slurm_task"))
        if same_task:
            try:
                if int(me.get("slurm_restart", 0)) > int(holder.get("slurm_restart", 0)):
                    return "SLURM re-queued its task"
            except (TypeError, ValueError):
                pass
        return None

    def _read(self):
        """(holder dict or None if unreadable, age in seconds, identity) or None if no file;
        identity: the file's bytes and times (inode numbers are reused at once on tmpfs)."""
        try:
            with open(self.path, "rb") as fh:
                st = os.fstat(fh.fileno())
                raw = fh.read(65536)
        except FileNotFoundError:
            return None
        except IsADirectoryError:
            raise JobError(f"{self.path}: a folder where the lock file goes; remove it") from None
        try:
            holder = json.loads(raw.decode("utf-8"))
            if not isinstance(holder, dict):
                holder = None
        except (ValueError, RecursionError):
            holder = None
        return holder, time.time() - st.st_mtime, (raw, st.st_mtime_ns, st.st_ino)

    # ---- taking and keeping it -------------------------------------------------------------
    def _create(self) -> bool:
        """Write our identity to a private file, then link it to the lock's name: the lock
        file appears whole or not at all."""
        tmp = f"{self.path}.{self.token}.new"
        with open(tmp, "w") as fh:
            json.dump(self._me(), fh, sort_keys=True)
        try:
            os.link(tmp, self.path)
            return True
        except FileExistsError:
            return False
        finally:
            os.remove(tmp)

    def acquire(self) -> "JobLock":
        self.token = secrets.token_hex(8)
        for _ in range(5):
            try:
                if self._create():
                    self.held, self.lost = True, False
                    self._start_heartbeat()
                    return self
            except OSError as exc:
                raise JobError(f"{self.path}: cannot write the lock ({exc.strerror})") from None
            found = self._read()
            if found is None:
                continue                      # released meanwhile: try again
            holder, age, identity = found
            why = self._why_stale(holder, age)
            if why is None:
                if holder is None:
                    raise JobError(f"{self.path}: a lock file that cannot be read yet (written "
                                   f"{age:.0f} s ago); it counts as stale after {self.grace:.0f} s")
                raise JobError(f"{self.path}: another run of this shard is working on this "
                               f"folder (host {holder.get('host')}, pid {holder.get('pid')}, "
                               f"refreshed {age:.0f} s ago); wait for it, or for its lease of "
                               f"{self.lease:.0f} s to run out if that run is gone")
            self._take_over(identity)
        raise JobError(f"{self.path}: could not take the lock (other runs keep taking it)")

    def _take_over(self, identity) -> None:
        """Move the stale lock away; if what moved is not the file judged stale (another run
        replaced it meanwhile), put it back."""
        away = f"{self.path}.{self.token}.stale"
        try:
            os.rename(self.path, away)
        except FileNotFoundError:
            return
        try:
            with open(away, "rb") as fh:
                st = os.fstat(fh.fileno())
                moved = (fh.read(65536), st.st_mtime_ns, st.st_ino)
            if moved != identity:
                try:
                    os.link(away, self.path)
                except FileExistsError:
                    pass
        finally:
            os.remove(away)

    def _start_heartbeat(self):
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name="job-lock-heartbeat",
                                        daemon=True)
        self._thread.start()

    def _beat(self):
        renewed = time.monotonic()
        while not self._stop.wait(self.heartbeat):
            ok = self.refresh()
            if ok is False:
                return
            if ok:
                renewed = time.monotonic()
            elif time.monotonic() - renewed > self.lease / 2:
                # a lease that cannot be renewed (a failing mount) will be taken: stop first
                self.lost = True
                return

    def refresh(self):
        """Renew the lease: True; False (and :attr:`lost`) if the lock is no longer ours; None
        if the file system would not answer (try again)."""
        try:
            found = self._read()
        except (OSError, JobError):
            return None
        if found is None or found[0] is None or found[0].get("token") != self.token:
            self.lost = True
            return False
        try:
            os.utime(self.path)
        except OSError:
            return None
        return True

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.heartbeat + 1)
            self._thread = None
        if self.held:
            found = self._read()
            if found is not None and found[0] is not None and found[0].get("token") == self.token:
                try:
                    os.remove(self.path)
                except FileNotFoundError:
                    pass
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
