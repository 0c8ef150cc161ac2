"""Reading files that anyone could have put in a study folder: regular files only, bounded.

A study folder is shared (a lab drive, a folder a colleague copied): a FIFO named
``P01.answers.jsonl`` blocks ``open`` for ever (SIGTERM cannot end it), a link to
``/dev/zero`` or a 2 GB sparse file is read whole into memory. Every reader of a study's
files (answers, session logs, study and config files) opens through :func:`open_regular`:

- the path is opened with ``O_NONBLOCK`` (a FIFO opens at once instead of waiting for a
  writer) and checked with ``fstat`` on the open descriptor (no race with a rename): only a
  regular file is read; a FIFO, a device, a socket or a folder is :class:`BadFile`;
- a symbolic link is followed only when its target stays inside ``root`` (when one is given);
- the size is checked before anything is read (``limit``), and the read itself stops at the
  limit (a file that grows while it is read is not read past it).

:class:`BadFile` is a :class:`~hitl_app.errors.LogFormatError` with a one-line message that
names the file with :func:`shown` (a newline in a file name cannot forge a line of output).
"""

from __future__ import annotations

import fcntl
import os
import stat
from pathlib import Path
from typing import BinaryIO

from hitl_app.errors import LogFormatError

__all__ = [
    "MAX_ANSWERS_BYTES",
    "MAX_CONFIG_BYTES",
    "MAX_LOG_BYTES",
    "BadFile",
    "open_regular",
    "read_bytes",
    "read_text",
    "shown",
]

#: An answers file: a few kB per questionnaire (a line per answer).
MAX_ANSWERS_BYTES = 16 * 1024 * 1024
#: A session log: a 4 h session at 25 Hz is about 0.4 GB.
MAX_LOG_BYTES = 2 * 1024**3 - 1
#: A study, sweep, questionnaire or session config file.
MAX_CONFIG_BYTES = 4 * 1024 * 1024


class BadFile(LogFormatError):
    """A file that is not read: not a regular file, a link out of its folder, too large."""


def shown(path: str | Path) -> str:
    """``path`` for a one-line message: as it is when every character is printable, else
    Python's escaped ``repr`` (a newline or a terminal escape in a name stays visible)."""
    text = str(path)
    return text if text.isprintable() else repr(text)


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISDIR, "a directory"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(
    path: str | Path, *, limit: int, what: str = "a file", root: str | Path | None = None
) -> tuple[BinaryIO, int]:
    """``path`` opened for reading in binary, and its size; :class:`BadFile` (one line)
    unless it is a regular file of at most ``limit`` bytes (inside ``root``, if given).
    A missing file raises :class:`FileNotFoundError` as ``open`` does."""
    p = Path(path)
    if root is not None and p.is_symlink():
        target = Path(os.path.realpath(p))
        base = Path(os.path.realpath(root))
        if target != base and base not in target.parents:
            raise BadFile(f"{shown(p)}: a link out of its folder (to {shown(target)}): not read")
    fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise BadFile(f"{shown(p)}: {_kind(st.st_mode)}, not {what}: not read")
        if st.st_size > limit:
            raise BadFile(
                f"{shown(p)}: {st.st_size} bytes, more than {what} may have ({limit}): not read"
            )
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
        fcntl.fcntl(fd, fcntl.F_SETFL, flags & ~os.O_NONBLOCK)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    return f, st.st_size


def read_bytes(
    path: str | Path, *, limit: int, what: str = "a file", root: str | Path | None = None
) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (:func:`open_regular`)."""
    f, _ = open_regular(path, limit=limit, what=what, root=root)
    with f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise BadFile(f"{shown(path)}: grew past {limit} bytes while read: not read")
    return data


def read_text(
    path: str | Path, *, limit: int, what: str = "a file", root: str | Path | None = None
) -> str:
    """The UTF-8 text of a regular file (:func:`read_bytes`); :class:`BadFile` if not text."""
    data = read_bytes(path, limit=limit, what=what, root=root)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise BadFile(f"{shown(path)}: not a text file (byte {err.start} is not UTF-8)") from None
