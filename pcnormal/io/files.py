"""Files and streams: opening input (``-`` for stdin), reading it whole, atomic output.

Every problem becomes an :class:`~pcnormal.errors.InputError` whose one-line message starts with
the file name. Output goes to a temporary file in the target folder that is renamed over the target
only once complete (and removed on any error); an existing file is only replaced when asked, and
never the file a cloud was read from.
"""

from __future__ import annotations

import contextlib
import io as _io
import os
import stat
import sys
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterator, Optional, Union

from ..errors import InputError

PathLike = Union[str, "os.PathLike[str]"]

STDIN_NAME = "<stdin>"
STDOUT_NAME = "<stdout>"


def _is_stdio(path) -> bool:
    return isinstance(path, str) and path == "-"


def _display(path) -> str:
    return str(path)


def _open_input(path) -> tuple[BinaryIO, str, Optional[Path]]:
    """Open ``path`` (or stdin for ``"-"``) for binary reading; fail with a clear InputError."""
    if _is_stdio(path):
        data = sys.stdin.buffer.read()
        if not data:
            raise InputError(f"{STDIN_NAME}: empty input")
        return _io.BytesIO(data), STDIN_NAME, None
    name = _display(path)
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{name}: is a directory, not a point-cloud file")
    try:
        f = open(p, "rb")
    except FileNotFoundError:
        raise InputError(f"{name}: no such file") from None
    except PermissionError:
        raise InputError(f"{name}: cannot read file (permission denied)") from None
    except OSError as e:
        raise InputError(f"{name}: cannot read file ({e.strerror or e})") from None
    try:
        st = os.fstat(f.fileno())
        size = st.st_size if stat.S_ISREG(st.st_mode) else None   # a pipe's size says nothing
    except OSError:
        size = None
    if size == 0:
        f.close()
        raise InputError(f"{name}: empty file")
    return f, name, p


def _read_all(f: BinaryIO, name: str) -> bytes:
    try:
        data = f.read()
    except OSError as e:
        raise InputError(f"{name}: cannot read file ({e.strerror or e})") from None
    if not data:
        raise InputError(f"{name}: empty file")
    return data


def _has_fileno(f) -> bool:
    try:
        f.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    return True


def _seekable(f) -> bool:
    try:
        return bool(f.seekable())
    except (AttributeError, ValueError, OSError):
        return False


def check_not_same(input_path: PathLike, output_path: PathLike) -> None:
    """Raise InputError if ``output_path`` would replace ``input_path`` (``"-"`` never does)."""
    if _is_stdio(input_path) or _is_stdio(output_path):
        return
    a, b = Path(input_path), Path(output_path)
    try:
        same = a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        same = False
    if same or a.resolve() == b.resolve():
        raise InputError(f"{output_path}: output would overwrite the input file")


def _check_target(path: PathLike, name: str, *, overwrite: bool,
                  source: Optional[Path] = None) -> Path:
    """:func:`_atomic_file`'s refusals, without creating anything (for a caller that has work
    to do before it writes): the input itself, a directory, an existing file unless
    ``overwrite``, a missing folder."""
    target = Path(path)
    if source is not None:
        check_not_same(source, target)
    if target.is_dir():
        raise InputError(f"{name}: is a directory")
    if (target.exists() or target.is_symlink()) and not overwrite:
        raise InputError(f"{name}: already exists (use --overwrite to replace it)")
    if not target.parent.is_dir():
        raise InputError(f"{name}: folder {str(target.parent)!r} does not exist")
    return target


@contextlib.contextmanager
def _atomic_file(path: PathLike, name: str, *, overwrite: bool,
                 source: Optional[Path] = None) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` through: a temporary file in the target folder, renamed
    over ``path`` when the ``with`` block completes and removed on any error (an OSError becomes
    an InputError naming ``name``). Refuses, before creating anything, to replace ``source``, a
    directory, or an existing file unless ``overwrite``, and a target in a missing folder."""
    target = _check_target(path, name, overwrite=overwrite, source=source)
    folder = target.parent
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise InputError(f"{name}: cannot write file ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise InputError(f"{name}: cannot write file ({e.strerror or e})") from None
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 160 else text[:157] + "..."


def _non_finite(name: str, n_bad: int, first: int, frame=None) -> InputError:
    """The error for points with non-finite coordinates (without ``--drop-invalid``); for an
    organised frame (``(width, height)``) its empty pixels, which an untiled run keeps."""
    if frame is not None:
        return InputError(f"{name}: an organised {frame[0]} x {frame[1]} frame with {n_bad} "
                          f"empty pixels (non-finite points), which only an untiled run keeps; "
                          f"--drop-invalid leaves them out")
    noun = "point has" if n_bad == 1 else "points have"
    return InputError(f"{name}: {n_bad} {noun} non-finite coordinates (first at index "
                      f"{first}); --drop-invalid skips them")
