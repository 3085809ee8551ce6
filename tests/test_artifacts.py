"""The artifact cache: stable hashes, one build under concurrency, no half-built entries."""

import multiprocessing as mp
import time
from pathlib import Path

import pytest

from synih.artifacts import Artifact, config_hash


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


def _hold(path, seconds):
    from synih.artifacts import file_lock

    with file_lock(path, "the test resource"):
        time.sleep(seconds)


def test_file_lock_names_its_holder_and_times_out(tmp_path, capsys):
    import os
    import socket

    from synih.artifacts import file_lock

    lock = tmp_path / "x.lock"
    holder = mp.get_context("spawn").Process(target=_hold, args=(lock, 8))
    holder.start()
    deadline = time.time() + 60
    while (not lock.exists() or not lock.read_text()) and time.time() < deadline:
        time.sleep(0.05)
    with pytest.raises(TimeoutError, match=f"still held by {holder.pid}@{socket.gethostname()}"):
        with file_lock(lock, "the test resource", timeout_s=0.5):
            pass
    assert f"waiting for the test resource, held by {holder.pid}@{socket.gethostname()}" in capsys.readouterr().out
    with file_lock(lock, "the test resource"):  # waits for the holder to finish, then holds it
        assert lock.read_text().strip() == f"{os.getpid()}@{socket.gethostname()}"
    holder.join()
    assert lock.read_text() == ""  # released: no holder named


def test_find_returns_matching_built_entries_newest_first(tmp_path):
    from synih.artifacts import find

    old = Artifact(tmp_path, "policy", {"task": "lift", "cameras": ["agentview"]})
    new = Artifact(tmp_path, "policy", {"task": "lift", "cameras": ["agentview"], "seed": 1})
    other = Artifact(tmp_path, "policy", {"task": "can", "cameras": ["agentview"]})
    for a in (old, new, other):
        a.build(lambda d: None)
        time.sleep(0.02)
    Artifact(tmp_path, "policy", {"task": "lift", "x": 1}).dir.mkdir(parents=True)  # never built
    assert find(tmp_path, "policy", task="lift") == [new.dir, old.dir]
    assert find(tmp_path, "policy", task="can", cameras=["agentview"]) == [other.dir]
    with pytest.raises(FileNotFoundError, match="no built policy artifact"):
        find(tmp_path, "policy", task="square")
