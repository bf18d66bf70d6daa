"""core/io/files.py: the one atomic writer (results, reports, job signatures, benchmark figures)."""
import json
import os
import stat

import numpy as np
import pytest

from core.io.files import FILE_MODE, atomic_output, write_json


def test_write_json_converts_numpy_and_replaces_whole_file(tmp_path):
    p = tmp_path / "sub" / "r.json"
    write_json(p, {"a": np.float32(0.5), "b": np.arange(3), "c": tmp_path})
    assert json.loads(p.read_text()) == {"a": 0.5, "b": [0, 1, 2], "c": str(tmp_path)}
    write_json(p, {"a": 1})
    assert json.loads(p.read_text()) == {"a": 1}
    assert stat.S_IMODE(os.stat(p).st_mode) == FILE_MODE
    assert sorted(os.listdir(p.parent)) == ["r.json"]  # no temporary left


def test_failed_write_keeps_old_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "r.json"
    write_json(p, {"old": True})
    with pytest.raises(ValueError):
        write_json(p, {"x": CircularRef()})
    assert json.loads(p.read_text()) == {"old": True}
    assert sorted(os.listdir(tmp_path)) == ["r.json"]


def test_concurrent_writers_get_distinct_temporaries(tmp_path):
    p = tmp_path / "same.exr"
    with atomic_output(p, suffix=".tmp.exr") as a, atomic_output(p, suffix=".tmp.exr") as b:
        assert a != b and a.name.startswith(".same.exr.") and a.name.endswith(".tmp.exr")
        a.write_text("a")
        b.write_text("b")
    assert p.read_text() == "a"  # the last to finish (a: the outer one) wins, whole
    assert sorted(os.listdir(tmp_path)) == ["same.exr"]


class CircularRef:
    """json.dumps falls back to str() for unknown objects; a self-referencing list still raises."""

    def tolist(self):
        x = []
        x.append(x)
        return x
