"""Atomic writes: a killed process never leaves a file or folder that looks complete but is not.

Temporaries are siblings named `.<name>.tmp-<pid>-<random>` (and `.<name>.old-<pid>` during a
folder swap); `remove_stale_temps` deletes those whose process is gone, matching the names exactly,
never by glob, so a `[` or `*` in a run folder's name cannot reach unrelated folders (issue 10).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

TMP, OLD = "tmp", "old"
_RANDOM = set("abcdefghijklmnopqrstuvwxyz0123456789_")  # what tempfile puts in its names


def _umask() -> int:
    """The process umask. /proc first: os.umask can only read it by setting it, a race with other threads."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _prefix(path: Path, kind: str) -> str:
    return f".{path.name}.{kind}-"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{_prefix(path, TMP)}{os.getpid()}-")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; the file should read as open() would make it
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _temp_owner(name: str, path: Path, kind: str) -> int | None:
    """The pid in `name` if it is one of `path`'s temporaries of `kind`, -1 for an unowned (older) one,
    None if it is anything else. Exact: `.bc.tmp-x.old-7` belongs to `bc.tmp-x`, not to `bc`."""
    prefix = _prefix(path, kind)
    if not name.startswith(prefix):
        return None
    rest = name[len(prefix) :]
    if kind == OLD:
        return int(rest) if rest.isdigit() else None
    pid, _, random = rest.partition("-")
    if pid.isdigit() and random and set(random) <= _RANDOM:
        return int(pid)
    return -1 if len(rest) == 8 and set(rest) <= _RANDOM else None  # mkdtemp's name before pids were added


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _temps(path: Path, kind: str) -> list[tuple[Path, int]]:
    if not path.parent.is_dir():
        return []
    found = ((path.parent / name, _temp_owner(name, path, kind)) for name in os.listdir(path.parent))
    return [(p, pid) for p, pid in found if pid is not None]


def recover_interrupted_swap(path: str | Path) -> bool:
    """If a kill fell between atomic_dir's two renames, put the previous complete folder back."""
    path = Path(path)
    if path.exists():
        return False
    olds = sorted((p for p, _ in _temps(path, OLD)), key=lambda p: p.stat().st_mtime)
    if not olds:
        return False
    os.replace(olds[-1], path)
    return True


def temp_targets(folder: str | Path) -> set[str]:
    """Names in `folder` that atomic temporaries (a write or swap under way, or left by a kill) belong to."""
    folder = Path(folder)
    found = set()
    for name in os.listdir(folder) if folder.is_dir() else []:
        if not name.startswith("."):
            continue
        for kind in (TMP, OLD):
            head, sep, _ = name[1:].rpartition(f".{kind}-")
            if sep and _temp_owner(name, folder / head, kind) is not None:
                found.add(head)
    return found


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Delete `path`'s temporaries left by killed processes (a live owner's are kept); returns them.

    Call after recover_interrupted_swap, which may still need an `.old-` folder.
    """
    path = Path(path)
    stale = [p for kind in (TMP, OLD) for p, pid in _temps(path, kind) if pid != os.getpid() and not _alive(pid)]
    for p in stale:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    return stale


def follow_umask(root: Path) -> None:
    """Give `root` and everything below it the modes mkdir / open would under the umask: mkdtemp
    makes 0700 and safetensors' save_file 0600, which leaves a checkpoint unreadable to a lab's group."""
    mask = _umask()
    os.chmod(root, 0o777 & ~mask)
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            path = os.path.join(folder, name)
            if os.path.islink(path):  # a link's target is not ours to change
                continue
            st = os.stat(path)
            os.chmod(path, (0o777 if stat.S_ISDIR(st.st_mode) else 0o666 | st.st_mode & 0o111) & ~mask)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it replaces `path` (an old `path` is removed).

    The swap is two renames, so at every instant `path` is either the old complete folder,
    absent, or the new complete folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f"{_prefix(path, TMP)}{os.getpid()}-"))
    try:
        yield tmp
        follow_umask(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        old = path.parent / f"{_prefix(path, OLD)}{os.getpid()}"
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
