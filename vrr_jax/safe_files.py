"""Never lose a user's data: the file-system primitives every writer of the package builds on.

Standard library only (floor 1). What each guarantees:

* :func:`rename_noreplace` moves a file or folder to a name that must not exist, atomically: on
  Linux through ``renameat2(RENAME_NOREPLACE)``, so a folder a user creates under that name a moment
  earlier is never replaced (plain ``rename`` replaces an empty folder and any file). Elsewhere it
  checks and renames (a window of microseconds, documented).
* :class:`Claim` is an exclusive claim on a name (a lock file made with ``O_CREAT | O_EXCL`` that
  records the owner's PID and host). A second claimant is refused while the owner lives; a claim
  left by a killed process is taken over. Two runs of one name, or two ``--resume`` of one chain,
  cannot both proceed.
* :func:`check_output_paths` checks every output of a command before any work: its folder exists
  and takes a new file (probed by creating one: a read-only folder or file system is found now, not
  after the work), it is not a folder, no two outputs share a path, and no output is an input.
* :func:`check_free_space` refuses work whose output will not fit on the disk (an HDF5 library
  meeting a full disk may crash the process instead of raising).
* :func:`is_environment_error` tells an error of the user's environment (full disk, read-only file
  system, permissions, missing folders, memory) from a bug of ours: the CLI exits 2 for the former.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import json
import os
import socket
import tempfile
import time
from pathlib import Path

__all__ = ["rename_noreplace", "Claim", "ClaimError", "pid_alive", "check_output_paths", "check_free_space",
           "is_environment_error", "ENVIRONMENT_ERRNOS"]

_RENAME_NOREPLACE = 1
_AT_FDCWD = -100


def _load_renameat2():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


_renameat2 = _load_renameat2()


def rename_noreplace(src: str | Path, dst: str | Path) -> None:
    """Rename ``src`` to ``dst``; ``FileExistsError`` if ``dst`` exists (a file, a folder, empty or not,
    or a symlink). Atomic where the kernel offers ``RENAME_NOREPLACE`` (Linux ≥ 3.15 on local file
    systems); elsewhere an existence check just before the rename."""
    src_b, dst_b = os.fsencode(os.fspath(src)), os.fsencode(os.fspath(dst))
    if _renameat2 is not None:
        if _renameat2(_AT_FDCWD, src_b, _AT_FDCWD, dst_b, _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST or err == errno.ENOTEMPTY:
            raise FileExistsError(errno.EEXIST, f"{dst} exists; not replaced", str(dst))
        if err not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):  # a real failure (ENOENT, EXDEV, …)
            raise OSError(err, f"cannot rename {src} to {dst}: {os.strerror(err)}")
    if os.path.lexists(dst):  # no RENAME_NOREPLACE here: check, then rename
        raise FileExistsError(errno.EEXIST, f"{dst} exists; not replaced", str(dst))
    os.rename(src, dst)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ClaimError(FileExistsError):
    """The name is claimed by a process that is still running."""


class Claim:
    """An exclusive claim on ``path`` (a lock file): ``with Claim(path, what="vrr run r"): ...``.

    The file is made with ``O_CREAT | O_EXCL`` and holds ``{"pid", "host", "what", "since"}``. A
    file whose process is gone (same host, PID not running), or one that cannot be read, is a claim
    left by a killed process: it is taken over (moved aside under a unique name first, so of two
    processes taking over only one wins). Released (removed) on exit, only if still ours.
    """

    def __init__(self, path: str | Path, *, what: str, subject: str | None = None):
        self.path = Path(path)
        self.what = what  # who claims, as the refusal of a second claimant names it
        self.subject = subject or str(self.path)  # what is claimed, in words
        self._token = f"{os.getpid()}-{time.time_ns()}"

    def _record(self) -> dict:
        return {"pid": os.getpid(), "host": socket.gethostname(), "what": self.what, "token": self._token,
                "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

    def _try_create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            json.dump(self._record(), fh)
        return True

    def _holder(self) -> dict | None:
        """The live claim's record, or None when the claim file is stale (or vanished)."""
        try:
            held = json.loads(self.path.read_text())
            pid, host = int(held["pid"]), str(held["host"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError):
            # Unreadable: a claimant killed between creating and writing it, unless it is that young.
            try:
                young = time.time() - self.path.lstat().st_mtime < 5.0
            except FileNotFoundError:
                return None
            return {"pid": "?", "what": "a process starting up"} if young else None
        if host != socket.gethostname():
            return held  # another machine's process: it cannot be checked, so it is respected
        return held if pid_alive(pid) else None

    def acquire(self) -> "Claim":
        for _ in range(20):
            if self._try_create():
                return self
            held = self._holder()
            if held is not None and held.get("pid") == os.getpid() and held.get("host") == socket.gethostname():
                return self  # this process holds it already (claims are per process); released by the outer one
            if held is not None:
                raise ClaimError(f"{held.get('what', 'another process')} (pid {held.get('pid')}) is using "
                                 f"{self.subject}; wait for it to finish or choose another name (a claim left by "
                                 f"a killed process is taken over automatically)")
            stale = self.path.with_name(f"{self.path.name}.stale-{self._token}")
            try:
                os.rename(self.path, stale)  # only one taker moves this file; the others find it gone
                os.unlink(stale)
            except FileNotFoundError:
                pass
        raise ClaimError(f"{self.path}: could not claim it (contended)")

    def release(self) -> None:
        try:
            if json.loads(self.path.read_text()).get("token") == self._token:
                os.unlink(self.path)
        except (OSError, ValueError):
            pass

    def __enter__(self) -> "Claim":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _probe_writable(folder: Path) -> None:
    """Create and remove a file in ``folder``: the only test that holds for root, ACLs and read-only
    file systems alike."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".vrr-write-probe-")
    except OSError as err:
        raise PermissionError(f"folder {str(folder) or '.'!r} cannot be written ({os.strerror(err.errno or 0)})"
                              ) from None
    os.close(fd)
    os.unlink(tmp)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def check_output_paths(outputs: dict[str, str | Path], inputs: dict[str, str | Path | None] | None = None
                       ) -> None:
    """Check, before any work, that each of ``outputs`` (``{label: path}``; the label names the flag
    or role in the message) can be written: its folder exists and takes a new file, the path is not
    a folder, no two outputs are one file, and none is one of ``inputs`` (``{label: path or None}``).
    Raises ``ValueError`` / ``FileNotFoundError`` / ``PermissionError`` naming the output."""
    inputs = {k: Path(v) for k, v in (inputs or {}).items() if v is not None}
    seen: dict[Path, str] = {}
    probed: set[Path] = set()
    for label, raw in outputs.items():
        path = Path(raw)
        folder = path.parent
        if not folder.is_dir():
            raise FileNotFoundError(f"{label} {raw}: folder {str(folder) or '.'!r} does not exist")
        if path.is_dir():
            raise IsADirectoryError(f"{label} {raw}: is a folder")
        for in_label, in_path in inputs.items():
            if _same_file(path, in_path):
                raise ValueError(f"{label} {raw} is the input {in_label} {in_path}; writing it would destroy "
                                 f"the input — choose another output name")
        key = path.resolve()
        if key in seen:
            raise ValueError(f"{label} {raw} and {seen[key]} are the same file; give them different names")
        seen[key] = f"{label} {raw}"
        if folder.resolve() not in probed:
            try:
                _probe_writable(folder)
            except PermissionError as err:
                raise PermissionError(f"{label} {raw}: {err}") from None
            probed.add(folder.resolve())


def check_free_space(folder: str | Path, needed_bytes: float, what: str) -> None:
    """Refuse (``OSError`` ENOSPC, with a message) when ``folder``'s disk has less than twice
    ``needed_bytes`` (plus 16 MiB) free."""
    import shutil

    free = shutil.disk_usage(folder).free
    want = 2 * float(needed_bytes) + (16 << 20)
    if free < want:
        raise OSError(errno.ENOSPC, f"{what} needs about {needed_bytes / 1e6:.1f} MB and the disk of "
                      f"{str(folder) or '.'!r} has {free / 1e6:.1f} MB free; free some space or write elsewhere")


# Errors of the machine a command runs on, not of our code: disk full, quota, read-only file
# system, permissions, missing or wrong kinds of paths, too many open files, an I/O error.
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOENT,
                                errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENOTEMPTY, errno.EMFILE,
                                errno.ENFILE, errno.EIO, errno.EFBIG, errno.ENAMETOOLONG, errno.EXDEV, errno.EBUSY,
                                errno.ETXTBSY, errno.ELOOP})


def is_environment_error(err: BaseException) -> bool:
    """Whether ``err`` comes from the environment (disk, permissions, memory), not from a bug."""
    if isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in str(err)[:200]:  # XLA's out-of-memory
        return True
    return isinstance(err, OSError) and err.errno in ENVIRONMENT_ERRNOS
