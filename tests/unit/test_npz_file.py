"""bridge.npz_file: the atomic .npz write both process records use."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.npz_file import save_npz_atomically


def test_the_file_is_written_whole_and_no_temporary_is_left(tmp_path):
    path = tmp_path / "record.npz"
    save_npz_atomically(path, t_us=np.arange(3), note=np.array("{}"))
    with np.load(path) as f:
        np.testing.assert_array_equal(f["t_us"], [0, 1, 2])
        assert str(f["note"]) == "{}"
    assert [p.name for p in tmp_path.iterdir()] == ["record.npz"]


def test_a_new_checkpoint_replaces_the_old_one_and_a_failed_one_keeps_it(tmp_path):
    path = tmp_path / "record.npz"
    save_npz_atomically(path, xi=np.zeros(2))
    save_npz_atomically(path, xi=np.ones(3))
    with np.load(path) as f:
        np.testing.assert_array_equal(f["xi"], np.ones(3))

    class Unsaveable:  # np.savez pickles objects: this one refuses
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    with pytest.raises(RuntimeError, match="cannot pickle"):
        save_npz_atomically(path, xi=np.array([Unsaveable()], dtype=object))
    with np.load(path) as f:  # the last complete checkpoint is still there
        np.testing.assert_array_equal(f["xi"], np.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["record.npz"]
