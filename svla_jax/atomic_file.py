"""Files written whole or not at all: written under a temporary name beside the target, then renamed onto it.

Readers never see a partial file. Processes that write the same file at once (test workers, evaluation
workers, two runs sharing a cache) each write their own temporary file, and the last rename wins.
"""
from __future__ import annotations

import contextlib
import os
import pathlib
import secrets
from collections.abc import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """A fresh temporary path in `path`'s directory, to write the file to.

    The file is renamed onto `path` when the block completes, and removed if the block raises. The
    temporary name ends in `.tmp`, so `np.save` should be given an open file rather than the name.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a name unique to this process and call, left for the writer to create: the file then gets the
    # permissions of any file written there (tempfile.mkstemp would make it readable by its owner only)
    temp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        yield temp
        os.replace(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.unlink(temp)
        raise
