"""gaphl.core.fileio: atomic writes leave the old file or the new one, never a partial
one; sha256 of known bytes."""

import dataclasses
import hashlib
import json
import os
import pathlib

import numpy as np
import pytest

from gaphl.core import fileio


def test_sha256_file_matches_hashlib_across_chunk_boundary(tmp_path):
    data = bytes(range(256)) * 5000  # 1.28 MB: more than one 1 MiB block
    p = tmp_path / "blob.bin"
    p.write_bytes(data)
    assert fileio.sha256_file(p) == hashlib.sha256(data).hexdigest()


def test_sha256_file_of_empty_file_is_the_empty_digest(tmp_path):
    p = tmp_path / "empty"
    p.write_bytes(b"")
    assert fileio.sha256_file(str(p)) == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"


def test_write_text_atomic_creates_parents_mode_644_and_no_temp_left(tmp_path):
    p = tmp_path / "a" / "b" / "note.txt"
    assert fileio.write_text_atomic(p, "hello\n") == p
    assert p.read_text() == "hello\n"
    assert oct(os.stat(p).st_mode & 0o777) == "0o644"
    assert sorted(x.name for x in p.parent.iterdir()) == ["note.txt"]


def test_write_json_atomic_converts_numpy_dataclass_tuple_path(tmp_path):
    @dataclasses.dataclass
    class Cfg:
        scale: float
        shape: tuple

    obj = {"b": np.float32(0.5), "a": np.arange(3), "cfg": Cfg(0.25, (2, 3)), "where": pathlib.Path("x/y")}
    p = fileio.write_json_atomic(tmp_path / "m.json", obj)
    text = p.read_text()
    assert text.endswith("}\n")
    assert json.loads(text) == {"b": 0.5, "a": [0, 1, 2], "cfg": {"scale": 0.25, "shape": [2, 3]},
                                "where": "x/y"}
    assert list(json.loads(text)) == ["b", "a", "cfg", "where"]  # insertion order kept by default
    fileio.write_json_atomic(p, {"b": 1, "a": 2}, sort_keys=True)
    assert p.read_text() == '{\n  "a": 2,\n  "b": 1\n}\n'


def test_failed_write_keeps_old_file_and_removes_temp(tmp_path):
    p = tmp_path / "m.json"
    fileio.write_json_atomic(p, {"ok": 1})
    with pytest.raises(TypeError):
        fileio.write_json_atomic(p, {"bad": object()})  # not JSON-serialisable

    def half_write(tmp):
        pathlib.Path(tmp).write_text('{"partial": ')
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fileio.write_atomic(p, half_write)
    assert json.loads(p.read_text()) == {"ok": 1}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.json"]


def test_save_figure_atomic_writes_a_png_by_suffix(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [0, 1])
    p = fileio.save_figure_atomic(fig, tmp_path / "plots" / "f.png", dpi=20)
    plt.close(fig)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(x.name for x in p.parent.iterdir()) == ["f.png"]
