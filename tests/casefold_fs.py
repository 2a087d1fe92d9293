"""A case-insensitive file system for the tests (FUSE, fusepy): ``python casefold_fs.py BACKING
MOUNT`` mounts BACKING at MOUNT with every name looked up in lower case, as a FAT drive or
Windows' and macOS' default file systems take names (these keep the case a name was written
with; this one stores it lowered, which is all the tests need: two names that differ only in
case are one file). This machine's kernel has no case-insensitive file system of its own (no
CONFIG_UNICODE for ext4 or tmpfs casefold, no XFS ascii-ci)."""
import errno
import os
import sys

from fuse import FUSE, FuseOSError, Operations


class CaseFolded(Operations):
    def __init__(self, backing):
        self.backing = backing

    def _real(self, path):
        return os.path.join(self.backing, path.lstrip("/").lower())

    def _call(self, func, *args):
        try:
            return func(*args)
        except OSError as exc:
            raise FuseOSError(exc.errno or errno.EIO) from None

    def getattr(self, path, fh=None):
        st = self._call(os.lstat, self._real(path))
        return {k: getattr(st, k) for k in ("st_mode", "st_nlink", "st_uid", "st_gid",
                                              "st_size", "st_atime", "st_mtime", "st_ctime",
                                              "st_ino")}

    def readdir(self, path, fh):
        return [".", ".."] + self._call(os.listdir, self._real(path))

    def mkdir(self, path, mode):
        return self._call(os.mkdir, self._real(path), mode)

    def rmdir(self, path):
        return self._call(os.rmdir, self._real(path))

    def unlink(self, path):
        return self._call(os.unlink, self._real(path))

    def rename(self, old, new):
        return self._call(os.rename, self._real(old), self._real(new))

    def link(self, target, source):
        return self._call(os.link, self._real(source), self._real(target))

    def chmod(self, path, mode):
        return self._call(os.chmod, self._real(path), mode)

    def utimens(self, path, times=None):
        return self._call(os.utime, self._real(path), times)

    def truncate(self, path, length, fh=None):
        return self._call(os.truncate, self._real(path), length)

    def create(self, path, mode, fi=None):
        return self._call(os.open, self._real(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)

    def open(self, path, flags):
        return self._call(os.open, self._real(path), flags)

    def read(self, path, size, offset, fh):
        return self._call(os.pread, fh, size, offset)

    def write(self, path, data, offset, fh):
        return self._call(os.pwrite, fh, data, offset)

    def flush(self, path, fh):
        return 0

    def fsync(self, path, datasync, fh):
        return self._call(os.fsync, fh)

    def release(self, path, fh):
        return self._call(os.close, fh)

    def statfs(self, path):
        st = self._call(os.statvfs, self._real(path))
        return {k: getattr(st, k) for k in ("f_bavail", "f_bfree", "f_blocks", "f_bsize",
                                              "f_favail", "f_ffree", "f_files", "f_flag",
                                              "f_frsize", "f_namemax")}


if __name__ == "__main__":
    FUSE(CaseFolded(os.path.abspath(sys.argv[1])), sys.argv[2], foreground=True, nothreads=True, use_ino=True)
