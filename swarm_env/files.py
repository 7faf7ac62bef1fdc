"""Files, safely: atomic writes, ``.npz`` archives read without pickle, and the one trust rule.

* :func:`atomic_write_bytes` / :func:`atomic_write_text`: a temporary file in the same folder and
  ``os.replace``, so a reader (or a resumed run after ``kill -9``) never sees half a file; the file
  gets the mode ``open()`` would give it (0666 less the umask).
* :func:`read_npz`: an ``.npz`` archive read with ``allow_pickle=False`` whose failures say what
  the file is (truncated, not an archive, missing arrays) and never suggest enabling pickle.
* :func:`trusted_file` / :func:`private_dir` / :func:`open_trusted`: a file the package executes or
  maps (the native kernel's shared library, an ahead-of-time package) is used only if it is a
  regular file (not a link) owned by the user, writable by nobody else, in a folder with the same
  properties; :func:`open_trusted` checks the file it opened (no race between check and use) and
  :class:`TrustedFile` gives a path to exactly that open file for ``dlopen``.
  :func:`make_private_dir` creates such a folder (mode 0700) or refuses one that is not.

The lowest floor of the project: the simulator, the agents and the command line all use these.
"""

from __future__ import annotations

import os
import stat
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["TrustedFile", "atomic_write_bytes", "atomic_write_text", "make_private_dir", "open_trusted", "private_dir",
           "read_npz", "sha256_file", "trusted_file"]


def _file_mode() -> int:
    """0666 less the process umask: the mode ``open()`` gives a new file (0644 with the usual umask)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write via a temporary file in the same folder and ``os.replace``: never a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp's 0600 would make results unreadable to others
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(path, text.encode())



def read_npz(path: str | os.PathLike[str], required: tuple[str, ...] = (), what: str = "an .npz archive") -> dict[str, np.ndarray]:
    """All arrays of the ``.npz`` file ``path`` (``allow_pickle=False``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a directory, an empty or truncated file, not an ``.npz`` archive, an array
            stored as pickled objects, or one of ``required`` missing; the message names the
            file and ``what`` it should be.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: a directory, expected {what}")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: an empty file, expected {what}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not {what} (not a zip archive; truncated, or another kind of file)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError as exc:
        if "pickle" in str(exc):  # an object array: not written by this project, and not loaded
            raise ValueError(f"{path}: holds pickled Python objects, which are never loaded; expected {what}") from None
        raise ValueError(f"{path}: not {what} ({exc})") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path}: a damaged or truncated archive, expected {what} ({type(exc).__name__}: {exc})") from None
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: not {what}: missing the array(s) {missing} (it has {sorted(data)})")
    return data


def private_dir(path: Path) -> bool:
    """``path`` is a real directory owned by the user, writable by nobody else (or not checkable here)."""
    if not hasattr(os, "getuid"):
        return True
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022


def trusted_file(path: Path) -> bool:
    """The one trust rule for a file the package executes or maps (a shared library, an
    ahead-of-time package): a regular file (not a link), owned by the user and writable by nobody
    else, in a directory of the same kind (:func:`private_dir`)."""
    if not hasattr(os, "getuid"):
        return path.is_file()
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        return False
    return private_dir(path.parent)


def make_private_dir(path: str | os.PathLike[str]) -> Path:
    """``path`` as a private directory of this user: created with mode 0700 (parents as needed) when
    missing, else checked (:func:`private_dir`).

    Raises:
        PermissionError: it exists but is not a directory of this user that only it can write (a
            link, another user's, or writable by group or others), or it cannot be created.
    """
    path = Path(path)
    try:
        path.mkdir(mode=0o700, parents=True)
    except FileExistsError:
        pass
    except OSError as exc:
        raise PermissionError(f"{path}: cannot create the folder ({exc.strerror or exc})") from None
    if not private_dir(path):
        raise PermissionError(f"{path} is not a folder of this user's that only it can write (a link, another "
                              "user's, or writable by group or others): it is not used")
    return path


class TrustedFile:
    """An open, checked file (:func:`open_trusted`); ``path`` names exactly that open file (on Linux
    ``/proc/self/fd/N``: what is loaded is what was checked, whatever happens to the name). Close it
    (or use it as a context manager) once loaded."""

    def __init__(self, fd: int, name: Path) -> None:
        self.fd, self.name = fd, name
        proc = f"/proc/self/fd/{fd}"
        self.path = proc if os.path.exists(proc) else str(name)

    def sha256(self) -> str:
        import hashlib

        h = hashlib.sha256()
        os.lseek(self.fd, 0, os.SEEK_SET)
        while chunk := os.read(self.fd, 1 << 20):
            h.update(chunk)
        return h.hexdigest()

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> TrustedFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_trusted(path: str | os.PathLike[str]) -> TrustedFile | None:
    """``path`` opened for reading if it passes the trust rule (:func:`trusted_file`), checked on the
    open file itself; None when it is missing or not trusted."""
    path = Path(path)
    if not hasattr(os, "getuid"):
        return TrustedFile(os.open(path, os.O_RDONLY), path) if path.is_file() else None
    if not private_dir(path.parent):
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | getattr(os, "O_NONBLOCK", 0))
    except OSError:  # missing, or a link (O_NOFOLLOW)
        return None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        os.close(fd)
        return None
    return TrustedFile(fd, path)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's content (hex)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()
