"""Where the programs write, and how they fail (docs/programs.md, "Exit codes"): :class:`UserError`,
:func:`run_program`, :class:`OutputFolder` (an advisory ``fcntl`` lock on ``<folder>/.stepreg.lock``),
atomic outputs."""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

from stepreg.data.io import atomic_write, file_identity, remove_stale_temporaries

__all__ = ["UserError", "EXIT_USAGE", "OutputFolder", "AppendLog", "write_json", "describe_os_error",
           "run_program", "unique_names"]

#: The exit status of a user error (a bad flag or file): one line names it and the fix.
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
LOCK_NAME = ".stepreg.lock"

# errno values of a write that failed because of where it writes, not because of the program
_WRITE_ERRORS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EEXIST, errno.ENOTDIR,
                 errno.EISDIR, errno.ENAMETOOLONG, errno.EFBIG}


class UserError(Exception):
    """A mistake the user can fix: the message names the flag or file and the fix.
    The programs print it as ``error: <message>`` and exit with status 2."""


def describe_os_error(err: OSError, flag: str = "--out") -> Optional[str]:
    """One line for an ``OSError`` that a write raised because of where it writes
    (full disk, read-only or missing folder, a file where a folder should be), naming
    the file and the fix; ``None`` for other errors (bugs keep their traceback)."""
    if err.errno not in _WRITE_ERRORS:
        return None
    where = os.fsdecode(err.filename) if err.filename else "the output"
    reason = err.strerror or os.strerror(err.errno)
    if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        fix = f"free some space there or choose another {flag}"
    elif err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        fix = f"choose a writable {flag}"
    else:
        fix = f"choose another {flag}"
    return f"cannot write {where}: {reason}: {fix}"


def run_program(main: Callable[[], int], *, prog: Optional[str] = None) -> int:
    """Call ``main()`` and return its exit status; a :class:`UserError` (or a write
    error of :func:`describe_os_error`) becomes one line on stderr and status 2;
    Ctrl-C (``KeyboardInterrupt``) becomes ``interrupted`` and status 130.

    stdout and stderr print what they cannot encode (a file name that is not valid UTF-8)
    as backslash escapes instead of failing."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, ValueError):  # not a TextIOWrapper (a test's capture)
            stream.reconfigure(errors="backslashreplace")
    prefix = f"{prog}: " if prog else ""
    try:
        return main()
    except (UserError, OSError) as err:
        line = str(err) if isinstance(err, UserError) else describe_os_error(err)
        if line is None:  # not a write error: a bug, with its traceback
            raise
        print(f"{prefix}error: {line}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    except KeyboardInterrupt:  # every file written so far is complete (atomic writes)
        print(f"{prefix}interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED


def _lock(fd: int) -> bool:
    """Try to take an exclusive advisory lock on ``fd`` without waiting."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: the folder is not held
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except (BlockingIOError, PermissionError):
        return False
    except OSError as err:  # pragma: no cover - a file system without locks (some network mounts)
        if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
            return True
        raise
    return True


class OutputFolder(contextlib.AbstractContextManager):
    """Hold ``path`` as a run's output folder for as long as the run runs (the kernel
    drops the lock when the process ends, however it ends); taking it removes the
    temporary files that killed writers left (:func:`stepreg.data.io.remove_stale_temporaries`).

    Creates the folder (and its parents). Raises :class:`UserError` naming ``flag``
    when ``path`` is a file, cannot be created or written, is held by another run (the
    message names that run's pid, command and start time), or is one of the input folders
    ``inputs`` (``{flag: folder}``) by any name (:func:`stepreg.data.io.file_identity`).
    Use it as a context manager, or call :meth:`release`.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with OutputFolder(folder) as out:
        ...     _ = write_json(out.path / "metrics.json", {"epe": 1.5})
        ...     try:
        ...         OutputFolder(folder)
        ...     except UserError as err:
        ...         print(str(err).split(" (")[0])
        --out ... is in use by another run
    """

    def __init__(self, path: Union[str, os.PathLike], *, flag: str = "--out",
                 inputs: Optional[Dict[str, Union[str, os.PathLike, None]]] = None) -> None:
        self.path = Path(path)
        self._fd: Optional[int] = None
        shown = f"{flag} {self.path}"
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"{shown} is a file, not a folder: choose another {flag}")
        for name, folder in (inputs or {}).items():
            if folder is not None and file_identity(folder) == file_identity(self.path):
                raise UserError(f"{shown} is {name} {folder} (by another name): the outputs would land among "
                                f"the inputs: choose another {flag}")
        self._lock_path = self.path / LOCK_NAME
        for _ in range(10):  # the lock file of a run that ends is removed: lock the file the name still names
            try:
                self.path.mkdir(parents=True, exist_ok=True)
                fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise UserError(f"{shown}: cannot create the folder or write in it ({err.strerror}): "
                                f"choose a writable {flag}") from None
            if not _lock(fd):
                owner = self._owner(fd)
                os.close(fd)
                raise UserError(f"{shown} is in use by another run ({owner}): wait for it to finish, "
                                f"or choose another {flag}")
            with contextlib.suppress(FileNotFoundError):  # removed meanwhile: try again
                if os.stat(self._lock_path).st_ino == os.fstat(fd).st_ino:
                    break
            os.close(fd)
        else:  # pragma: no cover - ten runs starting and ending on one folder at once
            raise UserError(f"{shown}: could not take its lock: choose another {flag}")
        self._fd = fd
        record = {"pid": os.getpid(), "command": shlex.join(sys.argv) if sys.argv else "",
                  "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds")}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode("utf-8", "backslashreplace"), 0)
        except OSError as err:
            self.release()
            raise UserError(f"{shown}: cannot write in the folder ({err.strerror}): choose a writable {flag}") from None
        self.stale_removed = remove_stale_temporaries(self.path)

    @staticmethod
    def _owner(fd: int) -> str:
        try:
            info = json.loads(os.pread(fd, 65536, 0).decode("utf-8", "replace") or "{}")
        except (OSError, ValueError):
            info = {}
        if not isinstance(info, dict) or "pid" not in info:
            return "another process"
        return f"pid {info.get('pid')}: {info.get('command', '?')}, started {info.get('started', '?')}"

    def release(self) -> None:
        """Let another run have the folder, removing the lock file (idempotent)."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._lock_path)  # still holding the lock: no other run has this file
            with contextlib.suppress(OSError):
                os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        self.release()


def write_json(path: Union[str, os.PathLike], obj: Any) -> Path:
    """``json.dumps(obj, indent=2)`` to ``path``, atomically."""
    return atomic_write(path, json.dumps(obj, indent=2) + "\n")


class AppendLog:
    """A JSON-lines log that only ever gains whole lines: each :meth:`write` appends
    one complete line with one ``write`` call; if that fails (a full disk), the file
    is cut back to its previous end and the ``OSError`` re-raised. An existing log is
    continued."""

    def __init__(self, path: Union[str, os.PathLike]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            atomic_write(self.path, b"")
        self._fd: Optional[int] = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def write(self, obj: Dict[str, Any]) -> None:
        line = (json.dumps(obj) + "\n").encode("utf-8")
        end = os.fstat(self._fd).st_size
        try:
            written = os.write(self._fd, line)
            if written != len(line):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
        except OSError as err:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, end)
            if err.filename is None:
                raise OSError(err.errno, err.strerror, str(self.path)) from err
            raise

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def unique_names(paths: Sequence[Union[str, os.PathLike]]) -> List[str]:
    """Distinct output stems for ``paths``: the file stems when they are distinct;
    else each with as many parent folders as it takes (Middlebury's ``im0.png`` in
    one folder per scene: ``Adirondack_im0``); else with the extension too
    (``L/scene.png`` and ``L/scene.bmp``: ``scene_png``, ``scene_bmp``). Raises
    :class:`UserError` when a path is given twice."""
    parts = [Path(os.path.abspath(p)).parts for p in paths]
    deepest = max((len(x) for x in parts), default=1)
    for with_suffix in (False, True):
        for depth in range(deepest):
            names = ["_".join([*x[:-1][len(x) - 1 - depth:], x[-1].replace(".", "_") if with_suffix
                               else Path(x[-1]).stem]) for x in parts]
            if len(set(names)) == len(names):
                return names
    seen: Dict[str, Any] = {}
    for name, path in zip(names, paths):
        if name in seen:
            raise UserError(f"{seen[name]} is given twice (as {path}): each pair writes its own outputs")
        seen[name] = path
    raise AssertionError("unreachable")  # pragma: no cover
