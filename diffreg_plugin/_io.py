"""Output files that never destroy data: atomic writes and output paths checked before work.

Every file the library writes (checkpoints, results, figures, match files) goes through
:func:`atomic_path`: it is written to a temporary file in the destination's folder and renamed
onto the destination only once complete, so a failed write (disk full, a size limit, an
interrupt) leaves the previous file intact and no partial file behind. :func:`check_output_path`
validates a path before a long run starts.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["atomic_path", "check_output_dir", "check_output_path", "write_json", "write_text"]


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` on success.

    The temporary name keeps the lower-cased suffix of ``path`` (``.npz``, ``.png``, ...), so
    writers that pick the format from the suffix (``np.savez``, ``savefig``) work on it. On any
    exception, including ``KeyboardInterrupt``, the temporary file is removed and ``path`` keeps
    its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:  # a fresh name; created with mode 0o666 minus the umask, as open() would
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix.lower()}"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp
        if path.exists():  # a replaced file keeps its permissions
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: PathLike, value: Any) -> Path:
    """Write ``value`` as indented JSON to ``path`` atomically; returns ``path``."""
    return write_text(path, json.dumps(value, indent=1))


def check_output_path(
    path: PathLike, name: str, suffixes: Iterable[str], protect: Iterable[Any] = ()
) -> Path:
    """Check an output path before any work: suffix, folder, and that it overwrites no input.

    Args:
        path: the output file.
        name: the argument's name for messages (``"--out"``).
        suffixes: the accepted suffixes, lower case (``.npz``); matched case-insensitively, and
            the path keeps its own case (``R.NPZ`` stays ``R.NPZ``).
        protect: the run's input files (None entries are skipped): the output may not resolve
            to any of them.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: naming ``name``: a wrong suffix, an existing directory, a folder that cannot
            be created or written, or a path that is one of the inputs.
    """
    out = Path(path)
    accepted = tuple(s.lower() for s in suffixes)
    if out.suffix.lower() not in accepted:
        raise ValueError(f"{name}: expected a {' or '.join(accepted)} file, got {str(out)!r}")
    if out.is_dir():
        raise ValueError(f"{name}: {str(out)!r} is a directory, expected a file")
    resolved = out.resolve()
    for source in protect:
        if source is not None and Path(source).resolve() == resolved:
            raise ValueError(f"{name}: {str(out)!r} is also an input; choose another file")
    folder = out.parent
    while not folder.exists():  # the nearest existing ancestor must be a writable folder
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{name}: cannot create the folder of {str(out)!r}: {folder} is a file")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{name}: the folder {folder} is not writable")
    if out.exists() and not os.access(out, os.W_OK):
        raise ValueError(f"{name}: {str(out)!r} exists and is not writable")
    return out


def check_output_dir(path: PathLike, name: str) -> Path:
    """Check an output folder before any work: a folder, or creatable and writable.

    Raises:
        ValueError: naming ``name`` when ``path`` is a file or its nearest existing ancestor is
            a file or not writable.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{name}: {str(out)!r} is a file, expected a folder")
    folder = out
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{name}: cannot create {str(out)!r}: {folder} is a file")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{name}: the folder {folder} is not writable")
    return out
