"""Atomic writes: the target holds the old content or the new, never a partial one, and no
temporary file is left behind."""

from __future__ import annotations

import json
import socket

import pytest

from synih.files import atomic_path, temp_name, write_json, write_text


def test_write_json_replaces_and_leaves_no_temp_files(tmp_path):
    write_json(tmp_path / "sub" / "r.json", {"b": 1, "a": [1, 2]})
    write_json(tmp_path / "sub" / "r.json", {"a": 2})
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["r.json"]
    assert json.loads((tmp_path / "sub" / "r.json").read_text()) == {"a": 2}
    assert write_text(tmp_path / "t.md", "x\n").read_text() == "x\n"


def test_a_failed_write_keeps_the_old_content(tmp_path):
    target = write_text(tmp_path / "table.csv", "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("the writer died")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]


def test_temp_names_keep_the_suffix_and_carry_host_and_pid(tmp_path):
    a, b = temp_name(tmp_path / "grid.png"), temp_name(tmp_path / "grid.png")
    assert a != b and a.suffix == ".png" and a.parent == tmp_path and a.name.startswith(".grid.tmp-")
    assert socket.gethostname() in a.name
