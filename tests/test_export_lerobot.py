"""LeRobot v3.0 export of a collected demonstration file: the layout LeRobot reads (info.json,
tasks / episodes / data parquet, one mp4 per camera, stats), and the round trip through synih's
own importer (images within codec loss, camera poses and T_AV->IH to 1e-6, actions exact)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from synih import keys
from synih.data.export_lerobot import STATE_NAMES, camera_key, export_lerobot, image_key, main
from synih.data.hdf5 import open_dataset
from synih.data.import_lerobot import LeRobotImportConfig, PoseSource, import_lerobot
from synih.data.import_lerobot import main as import_main

SIZE = 32


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from synih.data.collect import collect_demos

    path = tmp_path_factory.mktemp("export") / "demos.hdf5"
    collect_demos("Lift", path, num_demos=2, image_size=SIZE, workers=0, seed=0, horizon=80, progress=False)
    return path


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "lift"
    assert main([str(demos), str(out), "--task", "lift the red cube"]) == 0
    return out


def read_parquet(path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


def test_layout_is_lerobot_v3(demos, exported):
    info = json.loads((exported / "meta" / "info.json").read_text())
    with open_dataset(demos) as r:
        lengths = [r.num_samples[n] for n in r.demos]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["robot_type"] == "panda"
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(lengths) and info["splits"] == {"train": "0:2"}
    feats = info["features"]
    for cam in keys.CAMERAS:
        f = feats[image_key(cam)]
        assert f["dtype"] == "video" and f["shape"] == [SIZE, SIZE, 3] and f["names"][2] == "channels"
        assert np.asarray(f["info"]["intrinsics"]).shape == (3, 3)
    assert feats["observation.state"]["names"] == STATE_NAMES and feats["action"]["shape"] == [7]
    assert not any("/" in k for k in feats)  # LeRobot rejects '/' in feature names
    # No camera pose among the observation.* features a LeRobot policy takes as inputs.
    assert [k for k in feats if k.startswith("observation.")] == [image_key(c) for c in keys.CAMERAS] + ["observation.state"]

    data = read_parquet(exported / info["data_path"].format(chunk_index=0, file_index=0))
    assert data.num_rows == sum(lengths)
    assert data.column("index").to_pylist() == list(range(sum(lengths)))
    assert set(data.column_names) == {k for k, f in feats.items() if f["dtype"] != "video"}
    eps = read_parquet(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == lengths and eps[1]["dataset_from_index"] == lengths[0]
    assert eps[0]["tasks"] == ["lift the red cube"]
    vk = image_key(keys.AGENTVIEW)
    assert eps[1][f"videos/{vk}/from_timestamp"] == pytest.approx(lengths[0] / 20)
    assert eps[1][f"videos/{vk}/to_timestamp"] == pytest.approx(sum(lengths) / 20)
    assert len(eps[0][f"stats/{vk}/mean"]) == 3  # per-channel, [3, 1, 1]
    tasks = read_parquet(exported / "meta" / "tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == ["lift the red cube"]
    assert tasks.schema.pandas_metadata["index_columns"] == ["__index_level_0__"]

    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert set(stats) == {k for k in feats if k not in ("timestamp",)} | {"timestamp"}
    s = stats[image_key(keys.EYE_IN_HAND)]
    assert np.asarray(s["mean"]).shape == (3, 1, 1) and 0 <= np.min(s["min"]) <= np.max(s["max"]) <= 1
    assert {"min", "max", "mean", "std", "count", "q01", "q50", "q99"} <= set(stats["action"])
    assert stats["action"]["count"] == [sum(lengths)]


def test_videos_hold_every_frame(exported):
    import av

    for cam in keys.CAMERAS:
        path = exported / "videos" / image_key(cam) / "chunk-000" / "file-000.mp4"
        with av.open(str(path)) as c:
            n = sum(1 for _ in c.decode(video=0))
        info = json.loads((exported / "meta" / "info.json").read_text())
        assert n == info["total_frames"]


def test_round_trip_through_the_importer(demos, exported, tmp_path):
    out = tmp_path / "back.hdf5"
    cfg = LeRobotImportConfig(image_key(keys.AGENTVIEW), image_key(keys.EYE_IN_HAND),
                              pose=PoseSource("observation.state", tuple(STATE_NAMES[:7])), size=(SIZE, SIZE),
                              gripper_key="observation.state", gripper_names=tuple(STATE_NAMES[7:]),
                              env_name="Lift", camera_features=True, action_key="action")
    reports = import_lerobot(exported, None, out, cfg)
    assert [r["dropped"] for r in reports] == [0, 0]
    with open_dataset(demos) as a, open_dataset(out) as b:
        assert len(b.demos) == len(a.demos)
        for na, nb in zip(a.demos, b.demos):
            ea, eb = a.episode(na), b.episode(nb)
            np.testing.assert_allclose(eb.actions, ea.actions, atol=1e-6)
            for cam in keys.CAMERAS:
                np.testing.assert_allclose(eb.obs[f"obs/{cam}_extrinsic"], ea.obs[f"obs/{cam}_extrinsic"], atol=1e-6)
                np.testing.assert_allclose(eb.obs[f"obs/{cam}_intrinsic"], ea.obs[f"obs/{cam}_intrinsic"], atol=1e-5)
                x, y = (e.obs[f"obs/{cam}_image"].astype(np.float64) for e in (ea, eb))
                psnr = 10 * np.log10(255.0**2 / np.mean((x - y) ** 2))
                assert psnr > 30, f"{cam}: {psnr:.1f} dB after H.264"
            np.testing.assert_allclose(eb.obs["obs/robot0_eef_pos"], ea.obs["obs/robot0_eef_pos"], atol=1e-6)
            qa, qb = ea.obs["obs/robot0_eef_quat"], eb.obs["obs/robot0_eef_quat"]
            np.testing.assert_allclose(np.abs((qa * qb).sum(-1)), 1.0, atol=1e-5)  # same rotation (q ~ -q)
            np.testing.assert_allclose(eb.obs["obs/robot0_gripper_qpos"], ea.obs["obs/robot0_gripper_qpos"], atol=1e-6)
            np.testing.assert_array_equal(eb.dones, ea.dones)
            ta, tb = a.tensordict(na), b.tensordict(nb)
            np.testing.assert_allclose(tb[keys.T_AV_IH].numpy(), ta[keys.T_AV_IH].numpy(), atol=1e-6)


def test_round_trip_cli(exported, tmp_path):
    out = tmp_path / "cli.hdf5"
    argv = [str(exported), "--out", str(out), "--camera-features", "--action-key", "action",
            "--av-key", image_key(keys.AGENTVIEW), "--ih-key", image_key(keys.EYE_IN_HAND),
            "--pose-key", "observation.state", "--pose-names", *STATE_NAMES[:7], "--size", str(SIZE), str(SIZE)]
    assert import_main(argv) == 0 and out.is_file()


def test_bad_input_one_line_and_nothing_written(demos, exported, tmp_path, capsys):
    assert main([str(demos), str(exported)]) == 2  # exists, no --overwrite
    assert "already exists" in capsys.readouterr().err
    missing = tmp_path / "none"
    assert main([str(demos), str(missing), "--mask", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "mask/nope" in err and "\n" not in err
    assert not missing.exists() and not list(tmp_path.glob(".none.tmp-*"))  # no half dataset left
    assert main([str(tmp_path / "absent.hdf5"), str(missing)]) == 2
    with pytest.raises(ValueError, match="--calibration"):
        import_lerobot(exported, None, tmp_path / "x.hdf5", LeRobotImportConfig(image_key(keys.AGENTVIEW),
                       image_key(keys.EYE_IN_HAND), pose=PoseSource("observation.state", tuple(STATE_NAMES[:7]))))
    with pytest.raises(ValueError, match="'nope' \\(--action-key\\)"):
        import_lerobot(exported, None, tmp_path / "x.hdf5", LeRobotImportConfig(
            image_key(keys.AGENTVIEW), image_key(keys.EYE_IN_HAND), camera_features=True, action_key="nope",
            pose=PoseSource("observation.state", tuple(STATE_NAMES[:7]))))


def test_overwrite_replaces_only_when_complete(demos, exported, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(exported, out)
    (out / "stale.txt").write_text("from the old dataset")
    export_lerobot(demos, out, task="another task", overwrite=True)
    assert read_parquet(out / "meta" / "tasks.parquet").column("__index_level_0__").to_pylist() == ["another task"]
    assert not (out / "stale.txt").exists()  # replaced as a whole, not merged
    after = json.loads((out / "meta" / "info.json").read_text())
    assert after["total_episodes"] == 2 and camera_key(keys.AGENTVIEW, "extrinsics") in after["features"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy"]


@pytest.fixture(scope="module")
def demos_with_depth(demos, tmp_path_factory):
    """The demos with the agent camera's depth at every frame, as an RGB-D recording holds it."""
    import dataclasses

    import torch

    from synih.data import schema
    from synih.data.collect import env_config_from_env_args
    from synih.data.hdf5 import DemoWriter
    from synih.envs import make_env

    with open_dataset(demos) as src:
        env_args, valid = src.env_args, set(src.mask("valid"))
        episodes = {n: src.episode(n) for n in src.demos}
    config = dataclasses.replace(env_config_from_env_args(env_args, SIZE), render_cameras=(keys.AGENTVIEW,),
                                 nvs_depth=True)
    env = make_env(config)
    try:
        for ep in episodes.values():
            depth = torch.stack([env.reset_to_state(s, model_file=ep.model_file if t == 0 else None).get(keys.AV_DEPTH)
                                 for t, s in enumerate(ep.states)])
            ep.obs[schema.DEPTH_FIELD.name] = depth.movedim(-3, -1).numpy()
    finally:
        env.close()
    path = tmp_path_factory.mktemp("depth") / "rgbd.hdf5"
    with DemoWriter(path, env_args) as writer:
        for name, ep in episodes.items():
            writer.add(ep, name=name, split="valid" if name in valid else "train")
    return path


def test_depth_travels_as_a_16_bit_image_feature(demos_with_depth, tmp_path):
    """The agent view's depth is exported as a millimetre PNG per frame (``datasets.Image``'s
    ``{bytes, path}`` cells) outside ``observation.*``, and imported back to within 0.5 mm."""
    import io

    from PIL import Image

    from synih.data import schema
    from synih.data.export_lerobot import DEPTH_KEY

    out = tmp_path / "rgbd"
    info = export_lerobot(demos_with_depth, out)
    f = info["features"][DEPTH_KEY]
    assert f["dtype"] == "image" and f["shape"] == [SIZE, SIZE, 1] and f["info"]["depth_unit_m"] == 1e-3
    col = read_parquet(out / info["data_path"].format(chunk_index=0, file_index=0)).column(DEPTH_KEY).to_pylist()
    assert len(col) == info["total_frames"] and col[0]["path"] is None
    with Image.open(io.BytesIO(col[0]["bytes"])) as im:
        assert im.format == "PNG" and np.asarray(im).dtype == np.uint16
    stats = json.loads((out / "meta" / "stats.json").read_text())[DEPTH_KEY]
    assert np.asarray(stats["mean"]).shape == (1, 1, 1) and 0.1 < stats["min"][0][0][0] < stats["max"][0][0][0] < 5

    back = tmp_path / "back.hdf5"
    argv = [str(out), "--out", str(back), "--camera-features", "--action-key", "action",
            "--av-key", image_key(keys.AGENTVIEW), "--ih-key", image_key(keys.EYE_IN_HAND),
            "--pose-key", "observation.state", "--pose-names", *STATE_NAMES[:7], "--size", str(SIZE), str(SIZE),
            "--av-depth-key", DEPTH_KEY]
    assert import_main(argv) == 0
    with open_dataset(demos_with_depth) as a, open_dataset(back) as b:
        for na, nb in zip(a.demos, b.demos):
            fields = (*schema.ALL_FIELDS, schema.DEPTH_FIELD)
            da, db = (r.episode(n, fields=fields).obs[schema.DEPTH_FIELD.name] for r, n in ((a, na), (b, nb)))
            assert db.shape == da.shape and db.dtype == np.float32
            np.testing.assert_allclose(db, da, atol=5e-4 + 1e-6)

    # Resized on import by nearest neighbour, so no depth between an edge and what lies behind it.
    half = tmp_path / "half.hdf5"
    half_argv = [str(half) if a == str(back) else a for a in argv]
    size_at = half_argv.index("--size")
    half_argv[size_at + 1 : size_at + 3] = [str(SIZE // 2), str(SIZE // 2)]
    assert import_main(half_argv) == 0
    with open_dataset(demos_with_depth) as a, open_dataset(half) as b:
        da = a.episode(a.demos[0], fields=(*schema.ALL_FIELDS, schema.DEPTH_FIELD)).obs[schema.DEPTH_FIELD.name]
        db = b.episode(b.demos[0], fields=(*schema.ALL_FIELDS, schema.DEPTH_FIELD)).obs[schema.DEPTH_FIELD.name]
        np.testing.assert_allclose(db, da[:, 1::2, 1::2], atol=5e-4 + 1e-6)


def test_depth_refusals_one_line(demos, demos_with_depth, exported, tmp_path, capsys):
    import h5py

    from synih.data.export_lerobot import DEPTH_KEY

    mixed = tmp_path / "mixed.hdf5"
    mixed.write_bytes(demos_with_depth.read_bytes())
    with h5py.File(mixed, "a") as f:
        del f["data/demo_1/obs/agentview_depth"]
    assert main([str(mixed), str(tmp_path / "mixed")]) == 2
    err = capsys.readouterr().err.strip()
    assert "demo_1 lacks obs/agentview_depth" in err and "\n" not in err and not (tmp_path / "mixed").exists()

    base = [str(exported), "--out", str(tmp_path / "x.hdf5"), "--camera-features", "--action-key", "action",
            "--av-key", image_key(keys.AGENTVIEW), "--ih-key", image_key(keys.EYE_IN_HAND),
            "--pose-key", "observation.state", "--pose-names", *STATE_NAMES[:7], "--size", str(SIZE), str(SIZE)]
    assert import_main(base + ["--av-depth-key", image_key(keys.AGENTVIEW)]) == 2
    err = capsys.readouterr().err.strip()
    assert "dtype 'video', expected an 'image' feature" in err and "\n" not in err
    assert import_main(base + ["--av-depth-key", DEPTH_KEY]) == 2  # an export without depth
    assert f"feature {DEPTH_KEY!r} (--av-depth-key) not in the dataset" in capsys.readouterr().err
    assert import_main(base + ["--av-depth-key", DEPTH_KEY, "--depth-unit", "0"]) == 2
    assert "--depth-unit 0.0: expected metres per stored unit > 0" in capsys.readouterr().err
    assert not (tmp_path / "x.hdf5").exists()
