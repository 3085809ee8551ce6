"""The deployment log: chunked rows, never overwritten, intact after SIGKILL, damaged tails."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from synih.deploy_log import DeployLog, read_columns, read_meta, replay, summarize_log, write_frames


def row(t: int) -> dict:
    return {"step": t, "action": np.full(3, t, np.float32), "queried": t % 4 == 0,
            "obs/agentview_image": np.full((4, 4, 3), t, np.uint8), "timing/work_ms": float(t)}


def test_rows_round_trip_in_chunks_and_the_end_record_closes_the_log(tmp_path):
    log = DeployLog(tmp_path / "run", {"task": "lift"}, chunk_steps=4)
    for t in range(10):
        log.append(row(t))
    assert sorted(p.name for p in (tmp_path / "run").glob("steps-*")) == ["steps-00000000.npz", "steps-00000004.npz"]
    assert read_meta(tmp_path / "run")["stop_reason"] == "no end record (running or killed)"
    log.close("steps", {"success": 1})
    log.close("again")  # idempotent
    rows = list(replay(tmp_path / "run"))
    assert [int(r["step"]) for r in rows] == list(range(10))
    np.testing.assert_array_equal(rows[7]["action"], [7, 7, 7])
    assert rows[7]["obs/agentview_image"].dtype == np.uint8 and rows[7]["obs/agentview_image"][0, 0, 0] == 7
    info = read_meta(tmp_path / "run")
    assert (info["steps"], info["stop_reason"], info["final"], info["meta"]) == (10, "steps", {"success": 1}, {"task": "lift"})
    s = summarize_log(tmp_path / "run")
    assert (s["steps"], s["queries"], s["mean_ms"]["work_ms"]) == (10, 3, 4.5)
    assert write_frames(tmp_path / "run", tmp_path / "f.png", every=3).exists()


def test_an_existing_log_is_never_overwritten_and_rows_must_match_the_first(tmp_path):
    log = DeployLog(tmp_path / "run", {})
    log.append(row(0))
    with pytest.raises(ValueError, match="keys differing"):
        log.append({"step": 1})
    with pytest.raises(ValueError, match="'action' at step 1 has shape"):
        log.append({**row(1), "action": np.zeros(4)})
    log.close("steps")
    before = sorted((p.name, p.stat().st_size) for p in (tmp_path / "run").iterdir())
    with pytest.raises(ValueError, match="run: exists; a deployment log is never overwritten"):
        DeployLog(tmp_path / "run", {})
    assert sorted((p.name, p.stat().st_size) for p in (tmp_path / "run").iterdir()) == before
    with pytest.raises(ValueError, match="no such deployment log folder"):
        read_meta(tmp_path / "nothing")


def test_a_damaged_or_missing_chunk_ends_the_replay_there_with_one_warning(tmp_path, caplog):
    log = DeployLog(tmp_path / "run", {}, chunk_steps=3)
    for t in range(9):
        log.append(row(t))
    log.close("steps")
    (tmp_path / "run" / "steps-00000006.npz").write_bytes(b"PK\x03\x04 truncated")
    with caplog.at_level(logging.WARNING, logger="synih.deploy"):
        assert [int(r["step"]) for r in replay(tmp_path / "run")] == list(range(6))
    assert len(caplog.records) == 1 and "steps-00000006.npz is damaged" in caplog.text and "the 6 steps before it" in caplog.text
    caplog.clear()
    (tmp_path / "run" / "steps-00000003.npz").unlink()
    with caplog.at_level(logging.WARNING, logger="synih.deploy"):
        assert len(read_columns(tmp_path / "run")["step"]) == 3
    assert "steps from 3 are missing" in caplog.text


def test_a_log_killed_at_random_moments_always_replays_whole_chunks(tmp_path):
    from bench_scripts import load

    lengths = load("kill_test").log_kills(tmp_path, 10, np.random.default_rng(0))
    assert len(lengths) == 10 and max(lengths) > 0  # the kills landed while chunks were being written
