"""A run folder: claimed by one writer at a time, recognised by its marker, replaced only in part.

A folder becomes a run folder when a run first claims it (it must then be new or empty); the run
writes ``MARKER`` into it, and only a folder holding that marker is ever resumed or overwritten,
and then only the entries in ``RUN_ENTRIES`` are deleted. While a run works in the folder it holds
an exclusive ``fcntl.flock`` on ``LOCK``: the operating system releases it when the process ends,
however it ends, so a killed run never leaves a stale lock. A second writer is refused naming the
live holder's PID (from the kernel's lock table, ``/proc/locks``, where there is one; else the PID
the holder wrote into the lock file). A command that takes the lock writes its PID there only once
it has passed every check (:meth:`RunFolderLock.record_holder`), so a refused command leaves the
folder as it found it.
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
from pathlib import Path

from mwcnp_jax.errors import MwcnpError
from mwcnp_jax.io import atomic_write_json, read_json

MARKER = ".mwcnp-run"
LOCK = ".mwcnp-run.lock"
MARKER_RECORD = {"format": "mwcnp-run", "version": 1}
RUN_ENTRIES = (
    "config.json",
    "results.json",
    "results.md",
    "logs",
    "dataset",
    "checkpoints",
    "evaluation",
    "figures",
)


class RunFolderError(MwcnpError, ValueError):
    """The output folder cannot be used for this run."""


def check_output_path(out: Path) -> None:
    """Refuse an empty output path, or one that is the working directory or an ancestor of it
    (``--out ""``, ``.``, ``..``, ``/``): a run never writes among files it did not make."""
    if not str(out).strip() or str(out).strip() != str(out):
        raise RunFolderError(f"output path {str(out)!r} is empty or has surrounding spaces; name a folder")
    resolved, cwd = out.resolve(), Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise RunFolderError(
            f"output path {str(out)!r} is the working directory or above it "
            f"({resolved}); name a folder of its own"
        )


def is_run_folder(out: Path) -> bool:
    return (out / MARKER).is_file()


def mark_run_folder(out: Path) -> Path:
    """Write the marker that makes the existing folder ``out`` a run folder -> ``out``."""
    atomic_write_json(out / MARKER, MARKER_RECORD)
    return out


def _foreign_entries(out: Path) -> list[str]:
    """Entries of an existing folder that show it is not a run's and not empty."""
    if not out.is_dir() or is_run_folder(out):
        return []
    return sorted(p.name for p in out.iterdir() if p.name != LOCK)


class RunFolderLock:
    """An exclusive lock on ``out/LOCK``; ``release()`` (or the process's end) frees it. Taking
    it changes nothing in an existing lock file; :meth:`record_holder` writes this PID there."""

    def __init__(self, out: Path):
        self.path = out / LOCK
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise
            raise RunFolderError(
                f"output folder {out} is in use by another run ({_holder(self.path)}); "
                "wait for it to end or use another --out"
            ) from None
        self._fd: int | None = fd

    def record_holder(self) -> None:
        """Write this process's PID into the lock file (for systems without ``/proc/locks``)."""
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunFolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(lock_path: Path) -> str:
    """``"PID n"`` of the process holding the flock on ``lock_path``: from the kernel's lock
    table where it has one, else as the lock file records it (``"PID unknown"`` if neither)."""
    pid = flock_holder(lock_path)
    if pid is None:
        try:
            recorded = lock_path.read_text().strip()
        except OSError:
            recorded = ""
        pid = int(recorded) if recorded.isdigit() else None
    return "PID unknown" if pid is None else f"PID {pid}"


def flock_holder(path: Path, locks: Path = Path("/proc/locks")) -> int | None:
    """The PID the kernel's lock table ``locks`` names as holding a ``flock`` on the file
    ``path``; None where the table is missing or lists no holder of that file."""
    try:
        st = os.stat(path)
        table = locks.read_text()
    except OSError:
        return None
    device = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in table.splitlines():
        fields = line.split()
        # "1: FLOCK ADVISORY WRITE <pid> <maj:min:inode> 0 EOF"; waiters carry "->" after the id
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == device and fields[4].isdigit():
            return int(fields[4])
    return None


def claim_run_folder(out: Path) -> RunFolderLock:
    """Make or reuse ``out`` as a run folder and lock it -> the held lock.

    Refuses (``RunFolderError``, nothing written) an empty or ambiguous path, a path that is a
    file, an existing folder that holds files but no run, and a folder another run holds.
    """
    check_output_path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"output path {out} exists and is not a folder")
    foreign = _foreign_entries(out)
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise RunFolderError(
            f"output folder {out} holds files that no run wrote ({shown}; no {MARKER} "
            "marker); choose a new or empty folder"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = RunFolderLock(out)
    except OSError as err:
        raise RunFolderError(f"output folder {out} is not writable ({err.strerror})") from None
    try:
        if not is_run_folder(out):
            mark_run_folder(out)
        elif read_json(out / MARKER, "run folder marker") != MARKER_RECORD:
            raise RunFolderError(f"output folder {out} holds a run folder marker of another format")
    except BaseException:
        lock.release()
        raise
    return lock


def clear_run(out: Path) -> None:
    """Delete what a run wrote in the claimed run folder ``out`` (its ``RUN_ENTRIES`` only),
    ``config.json`` last: a deletion cut short leaves the config its remaining pieces belong to."""
    assert is_run_folder(out), out
    for name in sorted(RUN_ENTRIES, key=lambda name: name == "config.json"):
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
