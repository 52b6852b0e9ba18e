"""Records written as .npz atomically: a reader, or a process killed mid-write, finds the last
complete file, never half of one."""

from __future__ import annotations

import os

import numpy as np


def save_npz_atomically(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """``np.savez`` the named ``arrays`` to ``path`` through a temporary beside it, then rename.

    The rename (`os.replace`) is atomic on one file system, so ``path`` holds either the
    previous file or the new one. A failed write raises and leaves ``path`` as it was.
    """
    tmp = f"{os.fspath(path)}.tmp.npz"  # np.savez appends .npz to names without it
    try:
        np.savez(tmp, **arrays)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    os.replace(tmp, path)
