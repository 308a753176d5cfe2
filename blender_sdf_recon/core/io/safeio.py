"""Writing outputs without ever losing a user's data. No bpy.

Every file the package writes goes through :func:`atomic_write`: a temporary file of its own,
unique in the output's folder (``.NAME.sdfrecon-XXXXXXXX.tmp``, locked by the writer while it
lives), renamed over the output only once it is complete. Two runs writing one output each
leave a complete file from one of them, never a mixture; a failure, Ctrl-C or SIGTERM leaves
the old output as it was; a user's own ``NAME.part`` or ``NAME.tmp`` is never touched. A
writer killed outright (SIGKILL, power loss) leaves its hidden temporary behind: the next
write into the folder removes such files once nobody holds their lock.

Before any work the command line checks its outputs (:func:`check_writable`: the final and the
temporary names can be created there, their length included; :func:`refuse_same`: no output is
one of the inputs), holds :class:`FolderLock` on a folder it rebuilds, and keeps
:class:`OutputFolder`'s manifest of what a run wrote into a folder of results. SIGTERM and
SIGHUP become :class:`~.errors.Terminated`, a KeyboardInterrupt, so they clean up like Ctrl-C
(:func:`install_signal_handlers`).
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import stat
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import InputFileError, SDFReconError, Terminated

#: what marks a temporary of ours (never a user's file): ``.NAME.sdfrecon-XXXXXXXX.tmp``
TEMP_TAG = ".sdfrecon-"
TEMP_SUFFIX = ".tmp"
_RANDOM_CHARS = 8  # what tempfile.mkstemp adds
_TEMP_NAME = re.compile(r"^\..*" + re.escape(TEMP_TAG) + r"[a-z0-9_]{8}" + re.escape(TEMP_SUFFIX)
                        + "$")
#: a temporary nobody holds a lock on and older than this is a killed writer's (removed)
STALE_SECONDS = 60.0
#: disk-full and quota errors: said as such, naming the file
_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}

#: temporaries being written now (removed by the command line's last-resort cleanup)
_LIVE: set[str] = set()
_SWEPT: set[str] = set()
_LOCK = threading.Lock()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_NEW_FILE_MODE = 0o666 & ~_umask()


def kind_of(st: os.stat_result) -> str | None:
    """What a non-regular file is ("a folder", "a named pipe (FIFO)"...), None for a file."""
    mode = st.st_mode
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def check_regular(path, what: str = "file", error=SDFReconError) -> Path:
    """``path`` when it is a regular file (links followed); else ``error`` saying what it is:
    missing, a folder, a FIFO, a device..."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        hint = "" if p.is_absolute() else f" (a relative path is resolved from {os.getcwd()})"
        raise error(f"{what} not found: {p}{hint}.") from None
    except OSError as exc:
        raise error(f"{what} {p} cannot be read: {exc.strerror or exc}.") from None
    kind = kind_of(st)
    if kind == "a folder":
        raise error(f"the {what} {p} is a folder, not a file; give the file itself.")
    if kind is not None:
        raise error(f"the {what} {p} is {kind}, not a regular file; only files on disk can "
                    "be read (save the data to a file first).")
    return p


# --------------------------------------------------------------------------------------------
# names


def name_max(folder) -> int:
    """The longest file name (bytes) the file system of ``folder`` allows."""
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _cut(name: str, budget: int) -> str:
    raw = os.fsencode(name)
    if len(raw) <= budget:
        return name
    return raw[:max(budget, 0)].decode(sys.getfilesystemencoding(), "ignore")


def temp_prefix(name: str, folder) -> str:
    """The prefix of ``name``'s temporaries: ``.NAME.sdfrecon-``, NAME shortened so that the
    temporary's name fits the file system wherever the final name does."""
    budget = name_max(folder) - 1 - len(TEMP_TAG) - _RANDOM_CHARS - len(TEMP_SUFFIX)
    return "." + _cut(name, budget) + TEMP_TAG


def _folder(p: Path) -> Path:
    return p.parent if str(p.parent) else Path(".")


def write_error(p: Path, exc: OSError) -> SDFReconError:
    """An OSError while writing ``p`` as a sentence naming the file and what to do."""
    if exc.errno in _FULL:
        return SDFReconError(f"the disk is full (no space left on the device) while writing {p}; "
                             "nothing was replaced. Free some space or write to another disk.")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return SDFReconError(f"cannot write {p}: {exc.strerror} (the folder {_folder(p)} is "
                             "read-only or not yours). Choose another output.")
    if exc.errno == errno.ENAMETOOLONG:
        return SDFReconError(f"cannot write {p}: the name is too long for this file system; "
                             "choose a shorter one.")
    return SDFReconError(f"cannot write {p}: {exc.strerror or exc}.")


def check_name_length(path) -> Path:
    """Refuse an output name longer than its file system allows (before any work)."""
    p = Path(path)
    folder = _folder(p)
    limit = name_max(folder if folder.is_dir() else ".")
    length = len(os.fsencode(p.name))
    if length > limit:
        raise SDFReconError(f"the output name '{p.name[:40]}...' is {length} bytes long, more "
                            f"than the {limit} a file name may have here; choose a shorter "
                            "name.")
    return p


def check_writable(path) -> Path:
    """Before any work: refuse an output whose name cannot be created in its folder (too long
    for the file system, a read-only or missing folder). The temporary the write will use and,
    for a new output, the final name itself are created and removed again."""
    p = check_name_length(path)
    folder = _folder(p)
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=temp_prefix(p.name, folder),
                                   suffix=TEMP_SUFFIX)
    except OSError as exc:
        raise write_error(p, exc) from None
    try:
        os.close(fd)
    finally:
        os.unlink(tmp)
    if not os.path.lexists(p):
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            return p  # made meanwhile by someone else: its name works
        except OSError as exc:
            raise write_error(p, exc) from None
        try:
            os.close(fd)
        finally:
            os.unlink(p)
    return p


def refuse_same(outputs, inputs) -> None:
    """Refuse an output that is the same file as an input (``./x``, a symbolic or hard link to
    it included): ``outputs`` and ``inputs`` are (label, path) pairs, e.g. ("--out", "scan.ply"),
    ("the input", "scan.ply"); a path of None is skipped."""
    for out_label, out in outputs:
        if not out or not os.path.exists(out):
            continue
        for in_label, given in inputs:
            if not given:
                continue
            try:
                same = os.path.samefile(out, given)
            except OSError:
                same = False
            if same:
                raise SDFReconError(f"{out_label} '{out}' is the same file as {in_label} "
                                    f"'{given}'; writing it would destroy {in_label}. Give "
                                    f"{out_label} another name.")


# --------------------------------------------------------------------------------------------
# writing


def _lock_nb(fd: int) -> bool:
    """Take an exclusive lock on ``fd`` without waiting; False when another process holds it."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as exc:  # a file system without locks: the lock cannot protect anything
        if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
            return True
        raise


def sweep(folder, min_age: float = STALE_SECONDS) -> list[str]:
    """Remove the temporaries of killed writers in ``folder``: files named like ours, that no
    live writer holds a lock on, last written at least ``min_age`` seconds ago. Returns the
    names removed. Anything else (a user's ``.tmp`` or ``.part`` files) is never touched."""
    removed = []
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        if not _TEMP_NAME.match(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode) or now - st.st_mtime < min_age:
                continue
            fd = os.open(entry.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        except OSError:
            continue
        try:
            if _lock_nb(fd):
                os.unlink(entry.path)
                removed.append(entry.name)
        except OSError:
            pass  # in use (Windows cannot remove an open file), or gone meanwhile
        finally:
            os.close(fd)
    return removed


def _sweep_once(folder: Path) -> None:
    key = os.path.abspath(folder)
    with _LOCK:
        if key in _SWEPT:
            return
        _SWEPT.add(key)
    sweep(folder)


@contextmanager
def atomic_write(path, mode: str = "wb", newline=None, encoding=None, sweep_stale=True):
    """Write ``path`` through a temporary of its own in the same folder, locked while it is
    written, renamed over ``path`` when the block succeeds and removed if not (an error, a
    Ctrl-C, a SIGTERM). ``mode`` "wb" or "w" (text: ``newline``, ``encoding``, default
    UTF-8). A full disk is an :class:`SDFReconError` naming the file. The file gets the mode
    an existing output had (else the umask's default), not the temporary's private 0600."""
    p = Path(path)
    if p.is_dir():
        raise InputFileError(p, "is a folder; give a file name for the output.")
    folder = _folder(p)
    if sweep_stale:
        _sweep_once(folder)
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=temp_prefix(p.name, folder),
                                   suffix=TEMP_SUFFIX)
    except OSError as exc:
        raise write_error(p, exc) from None
    _LIVE.add(tmp)
    fh = None
    try:
        if "b" not in mode and encoding is None:
            encoding = "utf-8"
        fh = os.fdopen(fd, mode, newline=newline, encoding=encoding)
        _lock_nb(fh.fileno())
        try:
            previous = os.stat(p).st_mode & 0o7777
        except OSError:
            previous = _NEW_FILE_MODE
        if hasattr(os, "fchmod"):
            os.fchmod(fh.fileno(), previous)
        yield fh
        fh.flush()
        os.fsync(fh.fileno())
        if os.name == "nt":  # an open file cannot be renamed there
            fh.close()
        os.replace(tmp, p)  # still locked on POSIX: no sweeper can take it before the rename
        fh.close()
    except BaseException as exc:
        if fh is not None:
            try:
                fh.close()
            except OSError:
                pass
        else:
            os.close(fd)
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError | IsADirectoryError):
            raise write_error(p, exc) from None
        raise
    finally:
        _LIVE.discard(tmp)


def write_text(path, text: str) -> None:
    """``text`` to ``path`` atomically (UTF-8, ``\\n`` line ends)."""
    with atomic_write(path, "w", newline="\n") as fh:
        fh.write(text)


def write_json(path, data, indent=1, **kwargs) -> None:
    """``data`` as JSON to ``path`` atomically."""
    write_text(path, json.dumps(data, indent=indent, **kwargs) + "\n")


def remove_live_temporaries() -> None:
    """Remove every temporary still being written (the command line's last resort, after an
    interrupt that landed where no ``with`` block could clean up)."""
    for tmp in list(_LIVE):
        try:
            os.unlink(tmp)
        except OSError:
            pass
        _LIVE.discard(tmp)


# --------------------------------------------------------------------------------------------
# locks


class FolderLock:
    """An OS lock that says "this process writes ``folder``" (a collection being built): the
    lock file ``.NAME.lock`` beside the folder, locked with ``flock`` (``msvcrt.locking`` on
    Windows) for the life of the ``with`` block and removed after. The OS drops the lock of a
    killed process, so a stale lock file never blocks anyone. A second writer gets
    :class:`SDFReconError` naming the folder and the process that holds it."""

    def __init__(self, folder, what: str = "folder"):
        self.folder = Path(folder)
        self.what = what
        parent = _folder(self.folder)
        self.path = parent / (temp_prefix(self.folder.name, parent)[:-len(TEMP_TAG)] + ".lock")
        self.fd = None

    def __enter__(self):
        for _ in range(20):  # only a lock file removed by its holder as we opened it repeats
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise write_error(self.path, exc) from None
            if not _lock_nb(fd):
                # the holder writes its process id just after it takes the lock: a second
                # writer that comes in between waits a moment for it, to name the process
                holder = []
                for _wait in range(20):
                    try:
                        holder = os.pread(fd, 64, 0).decode("ascii", "replace").split()
                    except (OSError, AttributeError):
                        break
                    if holder:
                        break
                    time.sleep(0.025)
                os.close(fd)
                who = f"process {holder[0]}" if holder else "another process"
                raise SDFReconError(f"the {self.what} {self.folder} is being written by {who} "
                                    "right now; wait until it has finished, or choose another "
                                    "folder.")
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except OSError:
                same = False
            if not same:  # the holder removed the file as it let go: lock the new one
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
            self.fd = fd
            return self
        raise SDFReconError(f"cannot lock {self.path}; try again.")

    def __exit__(self, *exc):
        if self.fd is None:
            return False
        if os.name != "nt":
            try:
                os.unlink(self.path)  # while still locked: a waiter re-checks the inode
            except OSError:
                pass
        os.close(self.fd)
        self.fd = None
        return False


# --------------------------------------------------------------------------------------------
# signals


#: seconds a stop request may wait for the next progress check before the main thread is
#: interrupted wherever it is (every long step checks well within a second:
#: bench/cancel_bench.py)
STOP_GRACE_SECONDS = 5.0


def stop_signal() -> int:
    """The SIGTERM or SIGHUP the command line was asked to stop by (0: none)."""
    from .. import progress

    return progress.stop_requested()


def install_signal_handlers():
    """Treat SIGTERM and SIGHUP like Ctrl-C (and SIGINT the same way): :class:`Terminated`
    (a KeyboardInterrupt) is raised at the next progress check, where no helper thread is
    writing into an array (an exception raised at once, inside scipy's threaded queries,
    could free their buffers under them: a segmentation fault instead of the exit code). A
    step that does not check within :data:`STOP_GRACE_SECONDS`, or a second signal,
    interrupts the main thread at once. Returns a function that restores the previous
    handlers; does nothing outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    from .. import progress

    def interrupt_later():
        time.sleep(STOP_GRACE_SECONDS)
        if progress.stop_requested():
            import _thread

            _thread.interrupt_main()

    def handler(signum, frame):
        first = progress.stop_requested()
        if first:  # asked again, or the grace is over (interrupt_main comes as SIGINT)
            raise Terminated(first)
        progress.request_stop(signum)
        threading.Thread(target=interrupt_later, name="sdf-recon-stop", daemon=True).start()

    previous = {}
    for name in ("SIGTERM", "SIGHUP", "SIGINT"):
        sig = getattr(signal, name, None)
        # a handler set outside Python (Blender's own, under ``blender --python cli.py``) reads
        # as None and could not be put back: that signal stays Blender's to handle
        if sig is not None and signal.getsignal(sig) is not None:
            previous[sig] = signal.signal(sig, handler)

    def restore():
        progress.request_stop(0)
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


# --------------------------------------------------------------------------------------------
# folders of results

OUTPUTS_MANIFEST = "outputs.json"
OUTPUTS_FORMAT = "blender_sdf_recon.outputs"


class OutputFolder:
    """A folder of one command's results (``space generate``'s shapes, ``space interpolate``'s
    steps) and its manifest, ``outputs.json``: which files the last run wrote and whether it
    finished. A new run removes the files an earlier manifest lists that it does not write
    again, never anything else; a file that looks like a result (``pattern``) but that no
    manifest lists is refused before any work, with advice. The manifest is marked incomplete
    before the first file is replaced and complete after the last, so that ``evaluate-set``
    never scores a mixture of two runs."""

    def __init__(self, folder, command: str, pattern: str, legacy: str | None = None):
        self.root = Path(folder)
        self.command = command
        self.pattern = re.compile(pattern)
        self.legacy = legacy
        self.written: list[str] = []
        self.started = False
        if self.root.exists() and not self.root.is_dir():
            raise SDFReconError(f"the output {self.root} is a file; give a folder for the "
                                "results.")
        self.root.mkdir(parents=True, exist_ok=True)
        self.previous = self._previous()
        unknown = sorted(e.name for e in self.root.iterdir()
                         if self.pattern.match(e.name) and e.name not in self.previous)
        if unknown:
            shown = ", ".join(unknown[:3]) + (f" and {len(unknown) - 3} more"
                                              if len(unknown) > 3 else "")
            raise SDFReconError(f"the output folder {self.root} holds {shown}, which no earlier "
                                f"'{command}' recorded in {OUTPUTS_MANIFEST}; they would be "
                                "mixed with this run's results. Move them away or choose an "
                                "empty folder.")

    def _previous(self) -> set[str]:
        listed = read_outputs(self.root, complete_only=False)
        if listed is not None:
            return set(listed)
        if self.legacy and (self.root / self.legacy).is_file():
            # a summary of an older version, which had no manifest: its own results
            try:
                data = json.loads((self.root / self.legacy).read_text(encoding="utf-8"))
                rows = data.get("shapes") or data.get("steps") or []
                return {Path(r["file"]).name for r in rows if r.get("file")} | {self.legacy}
            except (OSError, ValueError, AttributeError, TypeError, KeyError):
                return set()
        return set()

    def check(self, names) -> None:
        """Before any work: every result name can be created here (length, permissions)."""
        longest = max(names, key=lambda n: len(os.fsencode(n)), default=None)
        if longest is not None:
            check_writable(self.root / longest)

    def path(self, name: str) -> Path:
        """Where result ``name`` goes; the manifest is marked incomplete before the first."""
        if not self.started:
            self._manifest(sorted(self.previous), complete=False)
            self.started = True
        self.written.append(name)
        return self.root / name

    def finish(self) -> None:
        """The manifest of this run, then the earlier results it did not write again removed."""
        if not self.started:
            self._manifest([], complete=False)
            self.started = True
        self._manifest(self.written, complete=True)
        for name in sorted(self.previous - set(self.written) - {OUTPUTS_MANIFEST}):
            try:
                (self.root / name).unlink()
            except FileNotFoundError:
                pass

    def _manifest(self, files, complete: bool) -> None:
        listed = sorted(set(files) | (set() if complete else set(self.written)))
        write_json(self.root / OUTPUTS_MANIFEST, {
            "format": OUTPUTS_FORMAT, "version": 1, "command": self.command,
            "complete": complete, "files": listed})


def read_outputs(folder, complete_only: bool = True) -> list[str] | None:
    """The files ``folder``'s ``outputs.json`` lists (None without one). ``complete_only``:
    refuse the manifest of a run that did not finish."""
    path = Path(folder) / OUTPUTS_MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SDFReconError(f"{path}: cannot be read as JSON ({exc}); remove it, and the "
                            "results it listed, to use the folder again.") from None
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(data, dict) or data.get("format") != OUTPUTS_FORMAT or \
            not isinstance(files, list) or not all(isinstance(f, str) and f and "/" not in f
                                                   and "\\" not in f and f not in (".", "..")
                                                   for f in files):
        raise SDFReconError(f"{path}: not a results manifest of blender_sdf_recon; remove it, "
                            "and the results it listed, to use the folder again.")
    if complete_only and data.get("complete") is not True:
        raise SDFReconError(f"the run that wrote {Path(folder)} did not finish ({path.name} is "
                            f"marked incomplete, '{data.get('command', '?')}'); run it again.")
    return files
