"""Writing into a run directory: whole files are replaced atomically, appends never follow a link.

A run directory may hold links a user (or an attacker) put there: `eval.json -> ~/.bashrc`,
`episodes.csv -> /etc/passwd`. Nothing here writes through one:
- `atomic_write` / `write_text` write a temporary file beside the target and rename it onto the
  target's name, which replaces a link itself, never what it points to; a crash leaves the old
  file or the new one, never half of one.
- `open_append` opens with `O_NOFOLLOW` (a link at that name is refused with one line) and can
  first cut the file back to a length (a resume drops the rows written after its checkpoint).
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from atari_dqn.errors import UserError


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def current_umask() -> int:
    """The process's umask (reading it means setting it: it is set straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp)` on a temporary file beside `path`, fsync it, and rename it onto `path`."""
    path = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:  # a read-only folder: name the file wanted, not the temporary one
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 600 would make it private, unlike the rest
        fsync_file(tmp)
        os.replace(tmp, path)
    except OSError as e:  # a full disk: nothing is left behind, and the error names the file wanted
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_text(path: Path, text: str) -> None:
    """Replace `path` with `text` atomically (a link at `path` is replaced, not followed)."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def open_append(path: Path, truncate_to: int | None = None) -> IO[str]:
    """Open `path` for appending text, creating it; refuse a link. With `truncate_to`, a longer
    file is first cut back to that many bytes."""
    flags = os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as e:
        if os.path.islink(path):
            raise UserError(f"{path} is a symbolic link; atari-dqn does not write through links "
                            f"(remove it, or start the run again with --force)") from None
        raise UserError(f"cannot open {path}: {e.strerror or e}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UserError(f"{path} is not a regular file")
        if truncate_to is not None and os.fstat(fd).st_size > truncate_to:
            os.ftruncate(fd, truncate_to)
        return os.fdopen(fd, "a", newline="", encoding="utf-8")
    except BaseException:
        os.close(fd)
        raise


def check_writable(path: Path, out_flag: str = "--out FILE") -> None:
    """Before a long evaluation: fail now, not after it, if its result cannot be written (`out_flag`:
    how the command is told another place, `--out FILE` for eval, `--out DIR` for inspect)."""
    parent = path.parent
    if path.is_dir() or not parent.is_dir() or not os.access(parent, os.W_OK) \
            or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"cannot write the result to {path}; pass {out_flag} in a writable place")
