"""Atomic file and folder writing: write to a temporary name, then rename."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched, so a
    reader never sees a half-written result.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def check_new_dir(path: str | os.PathLike, what: str = "a new output folder") -> None:
    """Refuse (``FgslamError``) a ``path`` that :func:`atomic_dir` cannot write: one that exists and is not an
    empty folder, or the current folder (a folder cannot be renamed onto the one a process works in)."""
    from fgslam.errors import FgslamError

    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise FgslamError(f"{path}: exists and is not an empty folder, expected {what}")
    if path.exists() and path.resolve() == Path.cwd().resolve():
        raise FgslamError(f"{path}: is the current folder, expected {what}")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; rename it onto ``path`` on success.

    ``path`` must not exist or be an empty folder. On an exception the temporary
    folder is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def check_results_dir(path: str | os.PathLike) -> Path:
    """``path`` as a results folder to be (``FgslamError`` where it is a file): checked before the work."""
    from fgslam.errors import FgslamError

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FgslamError(f"{out}: exists and is not a folder, expected a results folder (--out)")
    return out


@contextlib.contextmanager
def output_dir(path: str | os.PathLike, dataset_root: str | os.PathLike | None = None) -> Iterator[Path]:
    """The results folder ``path`` for the body's writes, created when missing.

    If the body fails and the folder was created here, it is removed again
    (with what the body wrote into it), so a failed run leaves nothing behind;
    a folder that existed before is left as it is. Refused (``FgslamError``): a
    path that is a file, and the dataset's own folder ``dataset_root`` (a run's
    ``arrivals.csv`` there would become the dataset's). (An empty path is the
    current folder here; the command line refuses ``--out ''``.)
    """
    from fgslam.errors import FgslamError

    out = check_results_dir(path)
    if dataset_root is not None and out.resolve() in (Path(dataset_root).resolve(),
                                                      (Path(dataset_root) / "groundtruth").resolve()):
        # (a run's speakers.csv and arrivals.csv would replace the dataset's, or its truth)
        raise FgslamError(f"{out}: is the dataset's own folder (or its groundtruth/), expected a separate results "
                          "folder")
    created = not out.exists()
    if not created and any(out.iterdir()):
        logging.getLogger(__name__).warning("%s: not empty; files there that this run does not write stay as "
                                            "they are", out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield out
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
