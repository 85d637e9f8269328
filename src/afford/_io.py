"""Atomic file writes: outputs appear complete or not at all.

Every stage writes through these helpers, so an interrupted run never leaves a
half-written file under its final name.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from afford._errors import InputError


def _file_mode() -> int:
    """What ``open()`` would give a new file under the process's umask (``mkstemp`` gives 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()  # read once, at import: os.umask has no read-only form and is process-wide

@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file lives in the same folder (so the rename is atomic on
    POSIX) and is removed if the block raises. The file gets the mode ``open()``
    would give it under the umask (not ``mkstemp``'s 0600), unless the block
    replaces it with a file of its own.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _FILE_MODE)  # an output is as readable as any file the user creates, not 0600
    finally:
        os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


# Advisory POSIX ``flock`` locks. Lock files are never deleted: a job may hold one open, and a new file by
# that name would be a second, unrelated lock. Where no lock can be taken (no ``fcntl``; a folder no job can
# write; a file system that refuses locks: NFS without lockd, Lustre mounted ``noflock``) a job runs unlocked.
_NO_FLOCK_ERRNOS = frozenset(e for e in (errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", None),
                                         errno.EINVAL) if e is not None)
_UNWRITABLE_ERRNOS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})


def _lock_file(lock_path: Path, *, shared: bool = False, wait: bool = True) -> int | None:
    """An open descriptor of ``lock_path`` holding a shared or exclusive ``flock``; ``None`` where no lock
    can be had. Raises ``BlockingIOError`` without ``wait`` when another job holds it."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o644)
    except OSError as exc:
        if exc.errno in _UNWRITABLE_ERRNOS:  # a folder no job can write: nothing to guard
            return None
        raise InputError(f"cannot create a lock file ({exc.strerror or exc})", path=lock_path) from None
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | (0 if wait else fcntl.LOCK_NB))
    except OSError as exc:
        os.close(fd)
        if isinstance(exc, BlockingIOError) or exc.errno not in _NO_FLOCK_ERRNOS:
            raise
        logging.getLogger("afford").warning("%s: the file system refuses locks (%s); running without one, so keep "
                                            "other jobs off this output", lock_path.parent, exc.strerror or exc)
        return None
    return fd


def shared_lock(lock_path: str | Path) -> IO[bytes] | None:
    """Take a shared ``flock`` on ``lock_path`` (several jobs may hold one; an exclusive one waits for them
    all). Returns the open lock file: the lock lasts until it is closed or collected. ``None`` where no lock
    can be had."""
    fd = _lock_file(Path(lock_path), shared=True)
    return None if fd is None else os.fdopen(fd, "rb", buffering=0)


@contextlib.contextmanager
def exclusive_lock(lock_path: str | Path, *, wait: bool = True, unlocked: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``lock_path`` and yield True; without ``wait``, yield False at once when
    another job holds it. Where no lock can be had, yield ``unlocked``: True lets a job go ahead, False keeps
    a caller from deleting what another job may be using."""
    try:
        fd = _lock_file(Path(lock_path), wait=wait)
    except BlockingIOError:
        yield False
        return
    if fd is None:
        yield unlocked
        return
    try:
        yield True
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def job_lock(lock_path: str | Path, busy: str) -> Iterator[None]:
    """Hold an exclusive lock on ``lock_path`` while a job writes what it guards; raise
    :class:`InputError` with ``busy`` at once when another job holds it.

    Two jobs writing one folder (two terminals, a relaunched cluster job) would otherwise delete each
    other's temporary files (:func:`remove_stale_temps` clears a kill's) or mix their outputs.
    """
    with exclusive_lock(lock_path, wait=False) as held:
        if not held:
            raise InputError(busy, path=Path(lock_path).parent)
        yield


def remove_stale_temps(folder: str | Path, names: Iterable[str] | None = None) -> None:
    """Delete the temporary files :func:`atomic_path` leaves in ``folder`` (``.<name>.*.tmp``) when a kill
    (SIGKILL, power loss) cuts a write short (an exception removes its own): those of ``names``, or every
    one when ``None`` (a folder only afford writes). A command calls it before it writes those files again,
    so that a rerun after a kill leaves no orphan (a checkpoint's is as large as the checkpoint)."""
    folder = Path(folder)
    patterns = [".*.tmp"] if names is None else [glob.escape(f".{name}.") + "*.tmp" for name in names]
    for pattern in patterns:
        for tmp in folder.glob(pattern):
            if tmp.is_file():
                tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", *, durable: bool = True, **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file for writing and rename it onto ``path`` when closed cleanly.

    ``durable`` also fsyncs the file before the rename and its folder after it (survives an OS
    crash, not just a killed process); thousands of small files (dataset images) skip it.
    """
    if "a" in mode or not any(m in mode for m in "wx"):
        # the temporary file starts empty: "a" would replace the file with the appended part alone
        raise ValueError(f"atomic_open writes a whole new file ('w' or 'x', text or binary), got mode {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode.replace("x", "w"), **kwargs) as f:
        yield f
        if durable:
            f.flush()
            os.fsync(f.fileno())
    if durable:
        _fsync_folder(Path(path).parent)  # the rename itself is durable only once the folder's entry is on disk


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # a platform without folder handles (Windows): the rename is as durable as it gets there
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a folder; the file's own data is already synced
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | Path, data: bytes, *, durable: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open` for ``durable``)."""
    with atomic_open(path, "wb", durable=durable) as f:
        f.write(data)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
        f.write("\n")


def file_above(path: str | Path) -> Path | None:
    """The nearest existing path above ``path`` when it is a file (nothing can be created below it), else None."""
    for parent in Path(path).parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def _check_writable(out: Path, option: str) -> None:
    """:class:`InputError` when nothing can be written at ``out``: its nearest existing folder (``out`` itself
    if it is one) does not let this user create files (a read-only mount, another user's folder)."""
    here = out if out.is_dir() else next((p for p in out.parents if p.exists()), None)
    if here is not None and not os.access(here, os.W_OK | os.X_OK):
        raise InputError(f"{option}: cannot write in {here} (permission denied or a read-only file system)", path=out)


def _check_not_input(out: Path, inputs: Iterable[str | Path], option: str) -> None:
    """:class:`InputError` when ``out`` is one of the command's ``inputs`` (it would be written over)."""
    for given in inputs:
        given = Path(given)
        try:
            same = out.exists() and given.exists() and os.path.samefile(out, given)
        except OSError:
            same = False
        if same or out.resolve() == given.resolve():
            raise InputError(f"{option} is an input of this command ({given}); writing it would destroy that input",
                             path=out)


def check_out_dir(out: str | Path, *, option: str = "--out", inputs: Iterable[str | Path] = ()) -> Path:
    """``out`` as a Path, or :class:`InputError` (naming ``option``) when it, or the nearest existing path
    above it, is a file (so it cannot become a folder), nothing can be written there, or it is one of
    ``inputs``; cheap, so callers check before any work."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{option} names a file, not a folder", path=out)
    if (blocker := file_above(out)) is not None:
        raise InputError(f"{option} cannot be created below {blocker}: it is a file, not a folder", path=out)
    _check_not_input(out, inputs, option)
    _check_writable(out, option)
    return out


def check_out_file(out: str | Path, *, option: str = "--out", give: str = "the file to write",
                   inputs: Iterable[str | Path] = ()) -> Path:
    """``out`` as a Path, or :class:`InputError` (naming ``option``, and ``give`` as what to name
    instead of a folder) when it is an existing folder, the nearest existing path above it is a
    file (so the file cannot be written), nothing can be written there, or it is one of ``inputs``
    (it would be written over); cheap, so callers check before any work."""
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{option} names a folder; give {give}", path=out)
    if (blocker := file_above(out)) is not None:
        raise InputError(f"{option} cannot be created below {blocker}: it is a file, not a folder", path=out)
    _check_not_input(out, inputs, option)
    _check_writable(out, option)
    return out


def sha256_file(path: str | Path, *, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
