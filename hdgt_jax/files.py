"""Writing the files a user keeps, so that a failed write loses nothing.

* ``atomic_file(path)``: the content goes to a temporary file beside ``path``, is flushed and
  fsynced, and replaces ``path`` by ``os.replace`` only when it is whole. A failing write
  (a full disk, ``ulimit -f``, an exception of the caller) leaves the previous file as it was
  and no temporary file behind, and raises an ``OSError`` naming ``path``.
* ``atomic_directory(path)``: a directory written as a whole: the caller fills a sibling
  temporary directory, which then takes the place of ``path`` (the previous directory is
  renamed aside first and removed last), so ``path`` holds the old set of files or the new
  one, never a mix.
* ``refuse_symlink(path)``: files the project rewrites inside a workdir are never written
  through a link (a link to some other file of the user would be overwritten).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from typing import IO


def refuse_symlink(path: str, what: str = "file") -> None:
    """ValueError naming ``path`` when it is a symbolic link."""
    if os.path.islink(path):
        raise ValueError(
            f"{path}: the {what} is a symbolic link (to {os.readlink(path)!r}); it is not "
            "written through a link: replace the link by a file or remove it"
        )


def check_writable(path: str, what: str = "output") -> None:
    """ValueError naming ``path`` when it cannot be written: a directory on the way that is
    not writable (checked before the work, not after it), or a link."""
    refuse_symlink(path, what)
    directory = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(directory):  # the nearest existing ancestor gets the new ones
        directory = os.path.dirname(directory)
    if not os.path.isdir(directory):
        raise ValueError(f"{path}: the {what} cannot be written: {directory} is not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise ValueError(
            f"{path}: the {what} cannot be written: {directory} is not writable (checked "
            "before the work)"
        )


def _named(error: OSError, path: str) -> OSError:
    if error.filename:  # already names a path
        return error
    return OSError(error.errno, f"cannot write {path}: {error.strerror or error}")


@contextlib.contextmanager
def atomic_file(path: str, mode: str = "w", **open_kwargs) -> Iterator[IO]:
    """A file object whose content replaces ``path`` when the block ends without an error
    (see the module docstring); ``mode`` is "w" or "wb"."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file: mode {mode!r}, expected 'w' or 'wb'")
    refuse_symlink(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _keep_mode(path, tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise _named(e, path) from e
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _keep_mode(path: str, tmp: str) -> None:
    """The new file gets the old one's permissions, or those the umask gives a new file
    (``mkstemp`` creates 0600)."""
    if os.path.exists(path):
        mode = os.stat(path).st_mode & 0o777
    else:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    os.chmod(tmp, mode)


@contextlib.contextmanager
def atomic_directory(path: str) -> Iterator[str]:
    """Yields a temporary directory beside ``path`` to fill; when the block ends without an
    error it becomes ``path`` (see the module docstring)."""
    refuse_symlink(path, "directory")
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=parent)
    old = None
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        if os.path.exists(path):
            old = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.", suffix=".old", dir=parent)
            os.rmdir(old)
            os.rename(path, old)
        os.rename(tmp, path)
    except OSError as e:
        if old is not None and not os.path.exists(path):
            os.rename(old, path)  # put the previous directory back
            old = None
        raise _named(e, path) from e
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        if old is not None and os.path.exists(old):
            shutil.rmtree(old)
