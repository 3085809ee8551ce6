"""Demonstration files and the training data pipeline, on a tiny dataset the test collects once
(3 Lift demos at 32 px from the real scripted expert and the real TorchRL env)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from synih import keys
from synih.data import schema
from synih.data.buffer import NVS_KEYS, load_buffer
from synih.data.hdf5 import DemoWriter, open_dataset
from synih.data.validate import DatasetError, validate_dataset
from synih.geometry import relative_pose

SIZE = 32
VAL_RATIO = 0.34  # 3 demos -> demo_2 is the validation demo


@pytest.fixture(scope="session")
def demos(tmp_path_factory) -> Path:
    from synih.data.collect import collect_demos

    path = tmp_path_factory.mktemp("data") / "lift" / "demos.hdf5"
    summary = collect_demos("Lift", path, num_demos=3, image_size=SIZE, workers=0, seed=0, horizon=80,
                            val_ratio=VAL_RATIO, progress=False)
    assert summary.demos == 3 and summary.total_demos == 3
    return path


def _assert_images_close(a: np.ndarray, b: np.ndarray, what: str):
    """Within a few grey levels: mean |a - b| < 0.25 and, per frame, at most 0.5% of pixels off by
    more than 4 (a single edge pixel can flip: the model_file XML round trip moves poses by ~1e-7
    and the cheap render has no anti-aliasing)."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16)).max(-1)  # [T, H, W]
    assert d.mean() < 0.25, f"{what}: mean grey-level difference {d.mean():.3f}"
    off = (d > 4).reshape(len(d), -1).mean(1)
    assert off.max() <= 0.005, f"{what}: frame {off.argmax()} has {off.max():.2%} pixels off by > 4 grey levels"


def _copy(src: Path, dst_dir: Path, name="demos.hdf5") -> Path:
    dst = dst_dir / name
    shutil.copy(src, dst)
    return dst


def _tree(path) -> dict:
    """{dataset path: array} and {group attrs} of a whole file, for exact comparisons."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
        for n in f["data"]:
            out[f"data/{n}.attrs"] = dict(f["data"][n].attrs)
        out["data.attrs"] = dict(f["data"].attrs)
    return out


def _assert_same_tree(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            assert a[k].keys() == b[k].keys(), k
            for kk in a[k]:
                assert np.array_equal(a[k][kk], b[k][kk]), (k, kk)
        else:
            assert np.array_equal(a[k], b[k]), k


# ------------------------------------------------------------------ schema
def test_collected_file_follows_the_robomimic_schema(demos):
    with h5py.File(demos, "r") as f:
        args = json.loads(f["data"].attrs["env_args"])
        assert args["env_name"] == "Lift" and args["env_type"] == 1 and isinstance(args["env_kwargs"], dict)
        assert list(f["mask/train"][()]) == [b"demo_0", b"demo_1"] and list(f["mask/valid"][()]) == [b"demo_2"]
        total = 0
        for name in ("demo_0", "demo_1", "demo_2"):
            g = f["data"][name]
            n = int(g.attrs["num_samples"])
            total += n
            assert "<mujoco" in g.attrs["model_file"] and g.attrs["seed"] >= 10_000_000
            assert g["actions"].shape == (n, 7) and g["states"].shape[0] == n and g["dones"][-1] == 1
            assert g["obs/agentview_image"].shape == (n, SIZE, SIZE, 3) and g["obs/agentview_image"].dtype == np.uint8
            assert g["obs/agentview_image"].compression == "gzip"
            assert g["obs/robot0_eye_in_hand_extrinsic"].shape == (n, 4, 4)
            assert g["obs/agentview_intrinsic"].shape == (n, 3, 3)
        assert f["data"].attrs["total"] == total
        seeds = [f["data"][n].attrs["seed"] for n in ("demo_0", "demo_1", "demo_2")]
        assert len(set(seeds)) == 3


def test_schema_round_trip(demos, tmp_path):
    with open_dataset(demos) as r:
        eps = {n: r.episode(n) for n in r.demos}
        td = r.tensordict("demo_0")
        splits = {"valid": r.mask("valid")}
    out = tmp_path / "copy.hdf5"
    with DemoWriter(out, schema.env_args("Lift"), val_ratio=VAL_RATIO) as w:
        for ep in eps.values():
            w.add(ep)
    with open_dataset(out) as r:
        assert r.demos == list(eps) and r.mask("valid") == splits["valid"]
        for n, ep in eps.items():
            back = r.episode(n)
            for k, v in ep.arrays().items():
                assert np.array_equal(back.arrays()[k], v), k
            assert back.model_file == ep.model_file and back.attrs["seed"] == ep.attrs["seed"]
    # tensordict <-> file layout: images CHW <-> HWC, derived camera keys consistent
    obs = schema.tensordict_to_obs(td)
    for k, v in eps["demo_0"].obs.items():
        assert np.array_equal(obs[k], v), k
    assert td[keys.AV_IMAGE].shape[1:] == (3, SIZE, SIZE)
    expect = relative_pose(td[keys.extrinsic_key(keys.AGENTVIEW)].double(), td[keys.extrinsic_key(keys.EYE_IN_HAND)].double())
    torch.testing.assert_close(td[keys.T_AV_IH], expect.float())
    assert td[keys.fovy_key(keys.AGENTVIEW)][0, 0] == pytest.approx(np.deg2rad(45.0), abs=1e-4)


def test_replaying_states_reproduces_poses_and_images(demos):
    """A fresh env rebuilt from each demo's model_file, set to stored states (every 3rd frame),
    renders the stored camera poses (to float32 rounding) and images."""
    from synih.data.collect import env_config_from_env_args
    from synih.envs import make_env

    with open_dataset(demos) as r:
        env = make_env(env_config_from_env_args(r.env_args, SIZE))
        try:
            for name in r.demos:
                ep = r.episode(name)
                ts = list(range(0, len(ep), 3))
                frames = torch.stack([env.reset_to_state(ep.states[t], model_file=ep.model_file if i == 0 else None)
                                      for i, t in enumerate(ts)])
                replay = schema.tensordict_to_obs(frames)
                for f in schema.CAMERA_FIELDS:
                    np.testing.assert_allclose(replay[f.name], ep.obs[f.name][ts], rtol=0, atol=1e-6, err_msg=f.name)
                for f in schema.IMAGE_FIELDS:
                    _assert_images_close(replay[f.name], ep.obs[f.name][ts], f"{name} {f.name}")
                for f in schema.PROPRIO_FIELDS:
                    np.testing.assert_allclose(replay[f.name], ep.obs[f.name][ts], rtol=0, atol=1e-6, err_msg=f.name)
        finally:
            env.close()


def test_rerender_from_a_stripped_file(demos, tmp_path):
    from synih.data.rerender import rerender

    stripped = tmp_path / "low_dim.hdf5"
    with h5py.File(demos, "r") as src, h5py.File(stripped, "w") as dst:
        src.copy(src["data"], dst, name="data")
        del dst["data/demo_1"]  # two demos keep the test short
        dst["data"].attrs["total"] = sum(dst["data"][n].attrs["num_samples"] for n in ("demo_0", "demo_2"))
        dst["mask/train"] = np.array([b"demo_0"], dtype="S")
        dst["mask/valid"] = np.array([b"demo_2"], dtype="S")
        for n in dst["data"]:
            for f in schema.RENDERED_FIELDS:
                del dst["data"][n][f.name]
    with pytest.raises(DatasetError, match="agentview_image: missing"):
        validate_dataset(stripped)
    validate_dataset(stripped, require_rendered=False)
    out = tmp_path / "rerendered.hdf5"
    info = rerender(stripped, out, image_size=SIZE, workers=0, progress=False)
    assert info["demos"] == 2
    with open_dataset(demos) as a, open_dataset(out) as b:
        assert b.demos == ["demo_0", "demo_2"] and b.mask("valid") == ["demo_2"] and b.mask("train") == ["demo_0"]
        for n in b.demos:
            ea, eb = a.episode(n), b.episode(n)
            assert np.array_equal(ea.states, eb.states) and np.array_equal(ea.actions, eb.actions)
            for f in schema.CAMERA_FIELDS:
                np.testing.assert_allclose(eb.obs[f.name], ea.obs[f.name], rtol=0, atol=1e-6, err_msg=f.name)
            for f in schema.IMAGE_FIELDS:
                _assert_images_close(eb.obs[f.name], ea.obs[f.name], f"{n} {f.name}")


# ------------------------------------------------------------------ validation errors
def _corrupt(demos, tmp_path, edit) -> Path:
    p = _copy(demos, tmp_path, "bad.hdf5")
    with h5py.File(p, "r+") as f:
        edit(f)
    return p


def _replace(f, path, value):
    del f[path]
    f[path] = value


def _one_line_error(path, *needles):
    before = Path(path).read_bytes() if Path(path).exists() else None
    with pytest.raises(DatasetError) as e:
        validate_dataset(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    for s in needles:
        assert s in msg, msg
    with pytest.raises(DatasetError):  # opening gives the same error
        open_dataset(path)
    assert (Path(path).read_bytes() if Path(path).exists() else None) == before  # reading changed nothing
    return msg


def test_validation_missing_key(demos, tmp_path):
    p = _corrupt(demos, tmp_path, lambda f: f["data/demo_1/obs"].__delitem__("robot0_eef_pos"))
    _one_line_error(p, "demo_1/obs/robot0_eef_pos", "missing")


def test_validation_wrong_shape(demos, tmp_path):
    def edit(f):
        q = f["data/demo_0/obs/robot0_eef_quat"][()]
        _replace(f, "data/demo_0/obs/robot0_eef_quat", q[:, :3])

    _one_line_error(p := _corrupt(demos, tmp_path, edit), "demo_0/obs/robot0_eef_quat", "shape", "(N, 4)")
    assert p.exists()


def test_validation_inconsistent_frame_count(demos, tmp_path):
    def edit(f):
        _replace(f, "data/demo_2/rewards", f["data/demo_2/rewards"][()][:-1])

    _one_line_error(_corrupt(demos, tmp_path, edit), "demo_2/rewards", "frames", "num_samples")


def test_validation_nan_pose(demos, tmp_path):
    def edit(f):
        T = f["data/demo_1/obs/agentview_extrinsic"][()]
        T[5, 0, 3] = np.nan
        _replace(f, "data/demo_1/obs/agentview_extrinsic", T)

    _one_line_error(_corrupt(demos, tmp_path, edit), "demo_1/obs/agentview_extrinsic", "frame 5", "non-finite")


def test_validation_non_orthonormal_rotation(demos, tmp_path):
    def edit(f):
        T = f["data/demo_0/obs/robot0_eye_in_hand_extrinsic"][()]
        T[3, :3, :3] *= 1.1
        _replace(f, "data/demo_0/obs/robot0_eye_in_hand_extrinsic", T)

    _one_line_error(_corrupt(demos, tmp_path, edit), "demo_0/obs/robot0_eye_in_hand_extrinsic", "frame 3", "orthonormal")


def test_validation_action_out_of_range(demos, tmp_path):
    def edit(f):
        a = f["data/demo_2/actions"][()]
        a[7, 2] = 1.5
        _replace(f, "data/demo_2/actions", a)

    _one_line_error(_corrupt(demos, tmp_path, edit), "demo_2/actions", "frame 7", "outside [-1, 1]")


def test_validation_wrong_image_dtype(demos, tmp_path):
    def edit(f):
        _replace(f, "data/demo_0/obs/agentview_image", f["data/demo_0/obs/agentview_image"][()].astype(np.float32))

    _one_line_error(_corrupt(demos, tmp_path, edit), "demo_0/obs/agentview_image", "uint8")


def test_validation_overlapping_splits(demos, tmp_path):
    def edit(f):
        _replace(f, "mask/valid", np.array([b"demo_0"] + [n for n in f["mask/valid"][()]]))

    _one_line_error(_corrupt(demos, tmp_path, edit), "mask/", "demo_0 is also in mask/", "disjoint")


def test_validation_demo_names_map_to_unique_episodes(demos, tmp_path):
    _one_line_error(_corrupt(demos, tmp_path, lambda f: f.copy("data/demo_1", "data/demo_01")),
                    "same demo number as", "unique demo_N")


def test_validation_truncated_and_non_hdf5_files(demos, tmp_path):
    blob = demos.read_bytes()
    for frac in (0.5, 0.9, 0.999):
        p = tmp_path / f"truncated_{frac}.hdf5"
        p.write_bytes(blob[: int(len(blob) * frac)])
        msg = _one_line_error(p)
        assert "not a readable HDF5 file" in msg or "corrupt or truncated" in msg, msg
    p = tmp_path / "text.hdf5"
    p.write_text("not hdf5 at all\n")
    _one_line_error(p, "not a readable HDF5 file")
    _one_line_error(tmp_path / "absent.hdf5", "no such file")


# ------------------------------------------------------------------ writing: crash safety, extension
_KILL_SCRIPT = """
import sys, time
from synih.data.hdf5 import DemoWriter, open_dataset
src, dst = sys.argv[1], sys.argv[2]
with open_dataset(src) as r:
    ep = r.episode(r.demos[0]); args = r.env_args
with DemoWriter(dst, args, extend=True) as w:
    while True:          # keeps writing until killed
        w.add(ep)
        print(w.num_demos, flush=True)
"""


def test_kill_during_write_leaves_the_previous_file(demos, tmp_path):
    target = _copy(demos, tmp_path)
    before = _tree(target)
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(demos), str(target)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    try:
        lines = [proc.stdout.readline() for _ in range(3)]  # 3 more demos are in the temporary file
        assert all(lines), lines
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    validate_dataset(target)
    _assert_same_tree(before, _tree(target))
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".demos.hdf5.tmp-")]
    assert leftovers, "the killed writer wrote into a temporary file next to the target"
    DemoWriter(target, schema.env_args("Lift")).abort()  # the next writer removes dead writers' files
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]
    _assert_same_tree(before, _tree(target))


def test_exception_during_write_discards_the_temporary_file(demos, tmp_path):
    target = _copy(demos, tmp_path)
    before = _tree(target)
    with open_dataset(demos) as r:
        ep = r.episode("demo_0")
    with pytest.raises(RuntimeError, match="boom"):
        with DemoWriter(target, schema.env_args("Lift"), extend=True) as w:
            w.add(ep)
            raise RuntimeError("boom")
    _assert_same_tree(before, _tree(target))
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]


def test_extension_keeps_demos_and_continues_numbering(demos, tmp_path):
    from synih.data.collect import collect_demos

    target = _copy(demos, tmp_path)
    before = _tree(target)
    s = collect_demos("Lift", target, num_demos=4, image_size=SIZE, workers=0, seed=0, horizon=80,
                      val_ratio=VAL_RATIO, progress=False)
    assert (s.demos, s.total_demos) == (1, 4)
    after = _tree(target)
    for k, v in before.items():  # every old demo unchanged
        if k.startswith("data/demo_"):
            if isinstance(v, dict):
                assert {a: str(b) for a, b in v.items()} == {a: str(b) for a, b in after[k].items()}, k
            else:
                assert np.array_equal(v, after[k]), k
    with open_dataset(target) as r:
        assert r.demos == ["demo_0", "demo_1", "demo_2", "demo_3"]
        assert r.mask("valid") == ["demo_2"] and r.mask("train") == ["demo_0", "demo_1", "demo_3"]
        attempts = [int(r.file["data"][n].attrs["attempt"]) for n in r.demos]
        assert attempts[3] > max(attempts[:3])
    # asking for no more than the file holds does nothing
    assert collect_demos("Lift", target, num_demos=2, image_size=SIZE, workers=0, progress=False).demos == 0
    with pytest.raises(ValueError, match="cannot extend"):
        collect_demos("Lift", target, num_demos=5, image_size=48, workers=0, progress=False)


def test_collection_committed_after_every_demo_gives_the_uninterrupted_file(demos, tmp_path, monkeypatch):
    """commit_every_s=0: the file is replaced after each demo (what a kill can at most lose); the
    demonstrations are the same as one commit at the end."""
    from synih.data.buffer import fingerprint
    from synih.data.collect import collect_demos

    commit, seen = DemoWriter.commit, []
    monkeypatch.setattr(DemoWriter, "commit", lambda self: (seen.append(self.num_demos), commit(self))[1])
    collect_demos("Lift", tmp_path / "demos.hdf5", num_demos=3, image_size=SIZE, workers=0, seed=0, horizon=80,
                  val_ratio=VAL_RATIO, progress=False, commit_every_s=0.0)
    assert seen == [1, 2, 3]  # the real commit, counted
    assert fingerprint(tmp_path / "demos.hdf5") == fingerprint(demos)


def test_collect_rejects_a_task_without_expert(tmp_path):
    from synih.data.collect import collect_demos

    with pytest.raises(ValueError, match="no scripted expert for 'Door'"):
        collect_demos("Door", tmp_path / "x.hdf5", 1, workers=0, progress=False)
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ buffer
@pytest.fixture(scope="module")
def buffer(demos):
    return load_buffer(demos)


def test_buffer_layout_splits_and_stats(demos, buffer):
    with open_dataset(demos) as r:
        train = {n: r.tensordict(n) for n in r.mask("train")}
        valid_len = sum(r.num_samples[n] for n in r.mask("valid"))
    frames = buffer.frames("train")
    assert frames.batch_size[0] == sum(td.batch_size[0] for td in train.values())
    assert buffer.frames("valid").batch_size[0] == valid_len
    assert frames[keys.AV_IMAGE].dtype == torch.uint8 and frames[keys.AV_IMAGE].shape[1:] == (3, SIZE, SIZE)
    assert isinstance(frames.get(keys.AV_IMAGE), type(frames.get(keys.ACTION)))  # memory-mapped
    assert "MemoryMapped" in type(frames.get(keys.AV_IMAGE)).__name__
    first = train["demo_0"]
    torch.testing.assert_close(frames[: first.batch_size[0]].select(*first.keys(True, True)).to_tensordict(), first)
    assert frames[schema.STEP][: first.batch_size[0]].tolist() == list(range(first.batch_size[0]))
    ep = buffer.episodes("train")
    assert ep.tolist() == [[0, train["demo_0"].batch_size[0]], [train["demo_0"].batch_size[0], frames.batch_size[0]]]
    actions = torch.cat([td[keys.ACTION] for td in train.values()]).double()
    st = buffer.stats()
    torch.testing.assert_close(st["min", keys.ACTION], actions.amin(0).float())
    torch.testing.assert_close(st["max", keys.ACTION], actions.amax(0).float())
    torch.testing.assert_close(st["mean", keys.ACTION], actions.mean(0).float())
    torch.testing.assert_close(st["std", keys.ACTION], actions.std(0, correction=0).float())
    pos = torch.cat([td[keys.EEF_POS] for td in train.values()]).double()
    torch.testing.assert_close(st["mean", keys.EEF_POS], pos.mean(0).float())


def test_buffer_is_cached_and_rebuilt_when_the_source_changes(demos, tmp_path):
    src = _copy(demos, tmp_path)
    b1 = load_buffer(src)
    stamp = (b1.path / "fingerprint.json").stat().st_mtime_ns
    time.sleep(0.01)
    assert (load_buffer(src).path / "fingerprint.json").stat().st_mtime_ns == stamp  # reused
    with h5py.File(src, "r+") as f:  # move demo_1 to the validation split
        _replace(f, "mask/train", np.array([b"demo_0"], dtype="S"))
        _replace(f, "mask/valid", np.array([b"demo_1", b"demo_2"], dtype="S"))
    b2 = load_buffer(src)
    assert (b2.path / "fingerprint.json").stat().st_mtime_ns != stamp
    assert b2.episodes("valid").shape[0] == 2 and b2.episodes("train").shape[0] == 1


def test_fingerprint_is_the_content_not_the_file(demos, tmp_path):
    from synih.data.buffer import fingerprint
    from synih.data.hdf5 import DIGEST_ATTR, demo_digest

    fp = fingerprint(demos)
    copy = _copy(demos, tmp_path)
    os.utime(copy, ns=(1, 1))  # another place, another mtime: the same demonstrations
    assert fingerprint(copy) == fp
    with open_dataset(demos) as reader:  # the same episodes written again, uncompressed this time
        episodes = [(n, reader.episode(n), split) for split in schema.MASKS for n in reader.mask(split)]
        env_args = json.loads(reader.file["data"].attrs["env_args"])
    with DemoWriter(tmp_path / "again.hdf5", env_args, compression=None) as w:
        for name, ep, split in sorted(episodes, key=lambda e: schema.demo_index(e[0])):
            w.add(ep, name=name, split=split)
    assert fingerprint(tmp_path / "again.hdf5") == fp
    with h5py.File(copy, "r+") as f:  # a file from elsewhere, without recorded digests: computed
        g = f["data/demo_1"]
        assert g.attrs[DIGEST_ATTR] == demo_digest(g)
        del g.attrs[DIGEST_ATTR]
    assert fingerprint(copy) == fp
    with h5py.File(copy, "r+") as f:  # one action changed: another fingerprint
        f["data/demo_1/actions"][3, 0] += 0.5
    assert fingerprint(copy) != fp


def test_policy_windows_swap_whole_in_hand_windows_for_synthesized_frames(buffer):
    from synih.data.buffer import ImageSwap

    frames = buffer.frames("train")
    n = frames.batch_size[0]
    synth = 255 - frames.get(keys.IH_IMAGE).as_subclass(torch.Tensor)  # one "synthesized" image per frame
    kw = dict(obs_horizon=2, pred_horizon=8, action_horizon=4)
    w = torch.arange(0, len(buffer.policy_windows("train", **kw)), 7)
    real = buffer.policy_windows("train", **kw).window(w)
    count = {}
    for prob in (0.0, 0.5, 1.0):
        gen = torch.Generator().manual_seed(3)
        out = buffer.policy_windows("train", swap=ImageSwap(keys.IH_IMAGE, synth, prob, gen), **kw).window(w)
        swapped = (out[keys.IH_IMAGE] != real[keys.IH_IMAGE]).flatten(1).any(-1)
        whole = (out[keys.IH_IMAGE] == 255 - real[keys.IH_IMAGE]).flatten(1).all(-1)
        assert torch.equal(swapped, whole)  # a window is swapped entirely or not at all
        assert torch.equal(out[keys.AV_IMAGE], real[keys.AV_IMAGE]) and torch.equal(out[keys.ACTION], real[keys.ACTION])
        count[prob] = int(swapped.sum())
    assert count[0.0] == 0 and count[1.0] == len(w) and 0 < count[0.5] < len(w), count
    with pytest.raises(ValueError, match="expected"):
        buffer.policy_windows("train", swap=ImageSwap(keys.IH_IMAGE, synth[: n - 1], 1.0), **kw)
    with pytest.raises(ValueError, match="prob=1.5"):
        ImageSwap(keys.IH_IMAGE, synth, 1.5)


def test_policy_windows_pad_at_episode_start_and_end(demos, buffer):
    O, P, A = 2, 16, 8  # noqa: E741  (obs / pred / action horizons, as in the docstring's formula)
    pw = buffer.policy_windows("train", batch_size=5, obs_horizon=O, pred_horizon=P, action_horizon=A)
    with open_dataset(demos) as r:
        eps = [r.tensordict(n) for n in r.mask("train")]
    lengths = [td.batch_size[0] for td in eps]
    per_ep = [L - P + A - 1 + (O - 1) + 1 for L in lengths]
    assert len(pw) == sum(per_ep)
    ep0, L = eps[0], lengths[0]
    # first window: starts at t = -(O-1); frame 0 and action 0 repeated
    w = pw.window(0)
    assert w[keys.AV_IMAGE].shape == (1, O, 3, SIZE, SIZE) and w[keys.ACTION].shape == (1, P, 7)
    assert torch.equal(w[keys.AV_IMAGE][0, 0], ep0[keys.AV_IMAGE][0]) and torch.equal(w[keys.AV_IMAGE][0, 1], ep0[keys.AV_IMAGE][0])
    assert torch.equal(w[keys.EEF_POS][0], ep0[keys.EEF_POS][[0, 0]])
    assert torch.equal(w[keys.ACTION][0], ep0[keys.ACTION][[0] + list(range(P - 1))])
    assert w[schema.STEP].item() == 0 and w[schema.EPISODE].item() == 0
    # second window: no padding at the start any more
    w = pw.window(1)
    assert torch.equal(w[keys.IH_IMAGE][0], ep0[keys.IH_IMAGE][[0, 1]]) and torch.equal(w[keys.ACTION][0], ep0[keys.ACTION][:P])
    # last window of episode 0: starts at L - P + A - 1, the last A - 1 actions repeat the final one
    w = pw.window(per_ep[0] - 1)
    s = L - P + A - 1
    idx = [min(t, L - 1) for t in range(s, s + P)]
    assert idx[-A:] == [L - 1] * A and idx[-A - 1] == L - 2  # the real last action, then A - 1 repeats
    assert torch.equal(w[keys.ACTION][0], ep0[keys.ACTION][idx])
    assert torch.equal(w[keys.AV_IMAGE][0], ep0[keys.AV_IMAGE][[s, s + 1]])
    assert w[schema.STEP].item() == s + O - 1
    # the next window is the first of episode 1 (never mixes episodes)
    w = pw.window(per_ep[0])
    assert w[schema.EPISODE].item() == 1 and torch.equal(w[keys.ACTION][0, 0], eps[1][keys.ACTION][0])
    # random batches: deterministic with a generator, shapes as declared
    b1 = buffer.policy_windows("train", batch_size=6, generator=torch.Generator().manual_seed(3)).sample()
    b2 = buffer.policy_windows("train", batch_size=6, generator=torch.Generator().manual_seed(3)).sample()
    assert b1.batch_size == (6,) and torch.equal(b1[keys.ACTION], b2[keys.ACTION])
    assert set(b1.keys(True, True)) >= set(pw.out_keys)


def test_window_sampler_rejects_bad_horizons(buffer):
    with pytest.raises(ValueError, match="obs_horizon"):
        buffer.policy_windows(obs_horizon=3, pred_horizon=2)
    with pytest.raises(ValueError, match="action_horizon"):
        buffer.policy_windows(obs_horizon=2, pred_horizon=4, action_horizon=4)


def test_nvs_frames_pair_both_views_of_one_frame(buffer):
    rb = buffer.nvs_frames("train", batch_size=8, generator=torch.Generator().manual_seed(0))
    b = rb.sample()
    assert b.batch_size == (8,) and set(NVS_KEYS) <= set(b.keys(True, True))
    frames = buffer.frames("train")[b["index"]]
    assert torch.equal(b[keys.AV_IMAGE], frames[keys.AV_IMAGE]) and torch.equal(b[keys.IH_IMAGE], frames[keys.IH_IMAGE])
    rel = relative_pose(frames[keys.extrinsic_key(keys.AGENTVIEW)].double(), frames[keys.extrinsic_key(keys.EYE_IN_HAND)].double())
    torch.testing.assert_close(b[keys.T_AV_IH], rel.float())
    assert b[keys.fovy_key(keys.EYE_IN_HAND)][0, 0] == pytest.approx(np.deg2rad(75.0), abs=1e-4)


def test_nvs_frames_of_the_first_demonstrations_only(buffer):
    bounds = buffer.episodes("train")
    first = buffer.nvs_source("train", num_episodes=1)
    assert first.batch_size[0] == int(bounds[0, 1] - bounds[0, 0])
    assert torch.equal(first[keys.IH_IMAGE], buffer.frames("train")[keys.IH_IMAGE][: int(bounds[0, 1])].as_subclass(torch.Tensor))
    batch = buffer.nvs_frames("train", batch_size=16, generator=torch.Generator().manual_seed(0), num_episodes=1).sample()
    assert set(batch[schema.EPISODE].tolist()) == {int(first[schema.EPISODE][0])}
    assert buffer.nvs_source("train", num_episodes=len(bounds)).batch_size == buffer.frames("train").batch_size
    for bad in (0, len(bounds) + 1):
        with pytest.raises(ValueError, match=f"num_episodes={bad}, expected 1..{len(bounds)}"):
            buffer.nvs_source("train", num_episodes=bad)


def test_multi_task_frames_pool_the_tasks_and_share_the_held_out_set(buffer):
    from synih.data.buffer import MultiTaskFrames

    pooled = MultiTaskFrames({"lift": buffer, "lift_again": buffer})
    assert pooled.splits == buffer.splits
    n = buffer.frames("train").batch_size[0]
    rb = pooled.nvs_frames("train", batch_size=4, generator=torch.Generator().manual_seed(0))
    assert len(rb) == 2 * n and rb.sample().batch_size == (4,)
    assert len(pooled.nvs_frames("train", num_episodes=1)) == 2 * int(buffer.episodes("train")[0].diff())
    held_out = pooled.spaced_frames("valid", 6)  # three from each task
    assert held_out.batch_size == (6,)
    torch.testing.assert_close(held_out[:3][keys.IH_IMAGE], buffer.spaced_frames("valid", 3)[keys.IH_IMAGE])
    with pytest.raises(ValueError, match="at least one"):
        MultiTaskFrames({})


def test_finer_agent_view_takes_the_agent_view_of_the_same_demonstrations_rendered_larger(demos, buffer, tmp_path):
    """The training set of a synthesizer reading a finer agent view: AV from the re-rendered file,
    everything else (in-hand target, poses, actions) the buffer's own; another file is refused."""
    from synih.data.buffer import FinerAgentView
    from synih.data.rerender import rerender

    fine_path = tmp_path / "demos.64px.hdf5"
    rerender(demos, fine_path, image_size=2 * SIZE, workers=0, progress=False)
    view = FinerAgentView(buffer, load_buffer(fine_path))
    assert view.splits == buffer.splits and view.path == buffer.path
    for split in buffer.splits:
        frames, base = view.frames(split), buffer.frames(split)
        assert frames.get(keys.AV_IMAGE).shape[-2:] == (2 * SIZE, 2 * SIZE)
        assert torch.equal(frames.get(keys.IH_IMAGE), base.get(keys.IH_IMAGE))
        assert torch.equal(frames.get(keys.ACTION), base.get(keys.ACTION))
    held = view.spaced_frames("valid", 4)
    shrunk = torch.nn.functional.interpolate(held.get(keys.AV_IMAGE).float(), size=SIZE, mode="area")
    assert (shrunk - buffer.spaced_frames("valid", 4).get(keys.AV_IMAGE).float()).abs().mean() < 12
    assert view.nvs_frames("train", batch_size=2).sample().get(keys.AV_IMAGE).shape[-2:] == (2 * SIZE, 2 * SIZE)
    two = tmp_path / "two"
    two.mkdir()
    with h5py.File(demos, "r") as src, h5py.File(two / "demos.hdf5", "w") as dst:  # another file: demo_1 dropped
        src.copy(src["data"], dst, name="data")
        del dst["data/demo_1"]
        dst["data"].attrs["total"] = sum(dst["data"][n].attrs["num_samples"] for n in ("demo_0", "demo_2"))
        dst["mask/train"] = np.array([b"demo_0"], dtype="S")
        dst["mask/valid"] = np.array([b"demo_2"], dtype="S")
    with pytest.raises(ValueError, match="split 'train' has .* frames.*not the same demonstrations re-rendered"):
        FinerAgentView(buffer, load_buffer(two / "demos.hdf5"))


def test_reprojected_agent_view_replays_the_demonstrations_into_the_in_hand_camera(demos, buffer, tmp_path):
    """The training set of a synthesizer reading the reprojected agent view: AV_IMAGE is the agent
    view at twice the size drawn in the in-hand camera (it agrees with the real in-hand image where
    it covers it), the rest is the buffer's; warps of other demonstrations are refused."""
    from synih.data.buffer import ReprojectedAgentView
    from synih.data.rerender import render_warps

    order = {split: buffer.demo_names(split) for split in buffer.splits}
    assert order == {"train": ["demo_0", "demo_1"], "valid": ["demo_2"]}
    done = render_warps(demos, tmp_path / "warps", order, size=16, source_size=2 * SIZE, workers=0, progress=False)
    assert done["frames"] == sum(len(buffer.frames(s)) for s in buffer.splits)
    view = ReprojectedAgentView(buffer, tmp_path / "warps")
    for split in buffer.splits:
        frames, base = view.frames(split), buffer.frames(split)
        assert frames.get(keys.AV_IMAGE).shape[1:] == (3, 16, 16)
        assert torch.equal(frames.get(keys.IH_IMAGE), base.get(keys.IH_IMAGE))
    held = view.spaced_frames("valid", 8)
    warp = held.get(keys.AV_IMAGE).float()
    ih = torch.nn.functional.interpolate(held.get(keys.IH_IMAGE).float(), size=16, mode="area")
    covered = (warp.sum(1, keepdim=True) > 0).expand_as(warp)
    assert covered.float().mean() > 0.4
    err, mirrored = ((warp - ih).abs()[covered].mean(), (warp - ih.flip(-2)).abs()[covered].mean())
    assert err < 0.7 * mirrored, (err, mirrored)
    swapped = {"train": ["demo_1", "demo_0"], "valid": ["demo_2"]}
    render_warps(demos, tmp_path / "swapped", swapped, size=16, workers=0, progress=False)
    with pytest.raises(ValueError, match="camera poses differ.*not this buffer's demonstrations"):
        ReprojectedAgentView(buffer, tmp_path / "swapped")


def test_a_recording_with_its_depth_is_reprojected_as_the_replay_reprojects_it(demos, buffer, tmp_path):
    """``obs/agentview_depth`` (an RGB-D agent camera's, in metres) is part of the schema where
    recorded: the file validates and its reprojection, read from the file alone, is the one the
    simulator's replay gives; a file without it, or with it at another size, is refused in one line."""
    import dataclasses

    from synih.data.collect import env_config_from_env_args
    from synih.data.rerender import render_warps, reproject_recorded
    from synih.envs import make_env

    with open_dataset(demos) as src:
        env_args, valid = src.env_args, set(src.mask("valid"))
        episodes = {n: src.episode(n) for n in src.demos}
    config = dataclasses.replace(env_config_from_env_args(env_args, SIZE), render_cameras=(keys.AGENTVIEW,), nvs_depth=True)
    env = make_env(config)
    try:
        for name, ep in episodes.items():  # what the camera measured at each frame, as a recording holds it
            depth = torch.stack([env.reset_to_state(s, model_file=ep.model_file if t == 0 else None).get(keys.AV_DEPTH)
                                 for t, s in enumerate(ep.states)])
            ep.obs[schema.DEPTH_FIELD.name] = depth.movedim(-3, -1).numpy()
    finally:
        env.close()
    recorded = tmp_path / "recorded.hdf5"
    with DemoWriter(recorded, env_args) as writer:
        for name, ep in episodes.items():
            writer.add(ep, name=name, split="valid" if name in valid else "train")
    validate_dataset(recorded)
    with h5py.File(recorded, "r") as f:
        assert f["data/demo_0/obs/agentview_depth"].shape == (len(episodes["demo_0"]), SIZE, SIZE, 1)

    order = {split: buffer.demo_names(split) for split in buffer.splits}
    reproject_recorded(recorded, tmp_path / "from_file", order, size=16, progress=False)
    render_warps(demos, tmp_path / "replayed", order, size=16, workers=0, progress=False)
    for split in order:
        a, b = (TensorDict.load_memmap(tmp_path / d / split).get(keys.AV_WARP) for d in ("from_file", "replayed"))
        assert a.shape == b.shape and (a.sum(1) > 0).float().mean() > 0.3
        assert (a != b).any(1).float().mean() < 0.01  # a pixel may fall the other side of an edge: float32 poses

    with pytest.raises(ValueError, match="demo_0 has no obs/agentview_depth") as err:
        reproject_recorded(demos, tmp_path / "none", order, size=16, progress=False)
    assert "\n" not in str(err.value) and not (tmp_path / "none").exists()
    wrong = tmp_path / "wrong.hdf5"
    shutil.copy(recorded, wrong)
    with h5py.File(wrong, "r+") as f:
        del f["data/demo_1/obs/agentview_depth"]
        f["data/demo_1"].create_dataset("obs/agentview_depth", data=np.ones((len(episodes["demo_1"]), 8, 8, 1), np.float32))
    with pytest.raises(DatasetError, match="demo_1/obs/agentview_depth: depth size \\(8, 8\\).*registered"):
        validate_dataset(wrong)

    # A recorded task's synthesizer trains on these reprojections (no simulator to replay).
    from hydra import compose, initialize_config_dir

    from synih.stages.inputs import nvs_buffer
    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import nvs_configs

    root = tmp_path / "data"
    (root / "strawberry").mkdir(parents=True)
    shutil.copy(recorded, root / "strawberry" / "demos.hdf5")
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["task=strawberry", "views=av_synih", "profile=smoke",
                                                       "nvs.model.av_source_size=0", f"data.root={root}"])
    synth = settings_from(cfg).synth
    size = nvs_configs(synth)[0].image_size
    view, _ = nvs_buffer(synth)
    assert (root / "strawberry" / f"demos.warp{size}").is_dir()
    expected = reproject_recorded(recorded, tmp_path / f"at{size}", order, size=size, progress=False)
    assert expected["frames"] == sum(view.frames(split).batch_size[0] for split in order)
    for split in order:
        assert torch.equal(view.frames(split).get(keys.AV_IMAGE),
                           TensorDict.load_memmap(tmp_path / f"at{size}" / split).get(keys.AV_WARP))


def test_extra_frames_join_training_only_and_must_match_the_buffer(buffer):
    """Frames from elsewhere (the states a policy drove to) are sampled with the demonstrations'
    training frames; held-out frames stay the demonstrations'; other image sizes are refused."""
    from synih.data.buffer import NVS_KEYS, WithExtraFrames

    extra = buffer.frames("valid").select(*NVS_KEYS).apply(lambda x: x.as_subclass(torch.Tensor).clone())
    extra.set(keys.IH_IMAGE, 255 - extra.get(keys.IH_IMAGE))  # marks them: no demonstration frame looks like this
    pooled = WithExtraFrames(buffer, [extra])
    assert pooled.splits == buffer.splits and pooled.path == buffer.path
    held = pooled.spaced_frames("valid", 4)
    assert torch.equal(held.get(keys.IH_IMAGE), buffer.spaced_frames("valid", 4).get(keys.IH_IMAGE))
    n_train, n_extra = buffer.frames("train").batch_size[0], extra.batch_size[0]
    sampled = pooled.nvs_frames("train", batch_size=512, generator=torch.Generator().manual_seed(0)).sample()
    marked = (sampled.get(keys.IH_IMAGE).unsqueeze(1) == extra.get(keys.IH_IMAGE).unsqueeze(0)).flatten(2).all(-1).any(1)
    share = marked.float().mean().item()
    assert abs(share - n_extra / (n_train + n_extra)) < 0.08  # uniform over the pooled frames
    valid = pooled.nvs_frames("valid", batch_size=64).sample()  # other splits: the buffer's own frames only
    assert not (valid.get(keys.IH_IMAGE).unsqueeze(1) == extra.get(keys.IH_IMAGE).unsqueeze(0)).flatten(2).all(-1).any()
    shared = WithExtraFrames(buffer, [extra], share=0.25).nvs_frames("train", batch_size=8,
                                                                      generator=torch.Generator().manual_seed(0))
    for _ in range(3):  # a fixed share of every batch: 2 of 8 extra, the last ones
        batch = shared.sample().get(keys.IH_IMAGE)
        hit = (batch.unsqueeze(1) == extra.get(keys.IH_IMAGE).unsqueeze(0)).flatten(2).all(-1).any(1)
        assert hit.tolist() == [False] * 6 + [True] * 2
    with pytest.raises(ValueError, match=r"share=1.0, expected a fraction in \(0, 1\)"):
        WithExtraFrames(buffer, [extra], share=1.0)
    small = extra.clone()
    small.set(keys.AV_IMAGE, small.get(keys.AV_IMAGE)[..., : SIZE // 2, : SIZE // 2].contiguous())
    with pytest.raises(ValueError, match=r"extra frames 0 hold .*pixels.*agentview.* of shape"):
        WithExtraFrames(buffer, [small])
    with pytest.raises(ValueError, match="lack"):
        WithExtraFrames(buffer, [extra.exclude(keys.T_AV_IH)])


# ------------------------------------------------------------------ parallel paths
@pytest.mark.slow
def test_parallel_collection_and_rerender_match_in_process(demos, tmp_path):
    """Spawned workers give the same demos as the in-process run (seeds, not workers, decide)."""
    from synih.data.collect import collect_demos
    from synih.data.rerender import rerender

    out = tmp_path / "par.hdf5"
    s = collect_demos("Lift", out, num_demos=3, image_size=SIZE, workers=2, seed=0, horizon=80,
                      val_ratio=VAL_RATIO, progress=False)
    assert s.demos == 3
    with open_dataset(demos) as a, open_dataset(out) as b:
        for n in a.demos:
            ea, eb = a.episode(n), b.episode(n)
            assert np.array_equal(ea.actions, eb.actions) and np.array_equal(ea.states, eb.states), n
    rr = tmp_path / "rr.hdf5"
    rerender(out, rr, image_size=SIZE, workers=2, progress=False)
    with open_dataset(out) as a, open_dataset(rr) as b:
        for n in a.demos:
            ea, eb = a.episode(n), b.episode(n)
            for f in schema.CAMERA_FIELDS:
                np.testing.assert_allclose(eb.obs[f.name], ea.obs[f.name], rtol=0, atol=1e-6, err_msg=f.name)
            for f in schema.IMAGE_FIELDS:
                _assert_images_close(eb.obs[f.name], ea.obs[f.name], f"{n} {f.name}")


def test_replay_bench_times_both_rebuild_arms_on_the_same_frames(demos, capsys):
    """bench/replay_speed.py: a rebuild at every demonstration against one when the MJCF changes,
    each demonstration of the same file (it exits if the two arms' frames differ)."""
    import bench_scripts

    rows = bench_scripts.load("replay_speed").main([str(demos), "--demos", "2", "--repeats", "1"])
    assert [r["replay"] for r in rows] == ["rebuild every demonstration", "rebuild when the MJCF changes"]
    assert rows[0]["speedup"] == pytest.approx(1.0) and all(r["s_per_demo"] > 0 for r in rows)
    assert "| rebuild when the MJCF changes |" in capsys.readouterr().out
