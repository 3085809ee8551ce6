"""The artifact cache: stable hashes, one build under concurrency, no half-built entries."""

import multiprocessing as mp
import time
from pathlib import Path

import pytest

from synih.artifacts import Artifact, config_hash, write_json_atomic


def test_hash_ignores_key_order_and_sees_values():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})


def _build(root, counter):
    def fn(d: Path):
        with open(counter, "a") as f:
            f.write("built\n")
        time.sleep(0.5)  # long enough that the other process is waiting on the lock
        (d / "model.txt").write_text("ok")

    Artifact(root, "policy", {"task": "lift"}).build(fn)


def test_concurrent_builders_build_once(tmp_path):
    counter = tmp_path / "count.txt"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_build, args=(tmp_path, counter)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert counter.read_text().count("built") == 1
    art = Artifact(tmp_path, "policy", {"task": "lift"})
    assert art.done and (art.dir / "model.txt").read_text() == "ok"


def test_failed_build_is_not_marked_done_and_is_redone(tmp_path):
    art = Artifact(tmp_path, "nvs", {"x": 1})

    def boom(d):
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        art.build(boom)
    assert not art.done
    _, built = art.build(lambda d: None)
    assert built and art.done
    _, built_again = art.build(lambda d: None)
    assert not built_again


def test_atomic_json_leaves_no_temp_files(tmp_path):
    write_json_atomic(tmp_path / "r.json", {"a": 1})
    write_json_atomic(tmp_path / "r.json", {"a": 2})
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    assert (tmp_path / "r.json").read_text().strip().startswith("{")
