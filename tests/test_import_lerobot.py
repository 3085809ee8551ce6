"""LeRobot v3 import on a small dataset written here in the real layout: meta/info.json, episode
metadata and frames as parquet (pyarrow), two cameras as H.264 mp4 files (PyAV) holding several
episodes each. Checks frames, images, per-frame T_AV->IH (pose feature and forward kinematics of a
tiny MJCF arm), intrinsics, tolerance-based frame dropping and the one-line errors."""

from __future__ import annotations

import json
from fractions import Fraction

import h5py
import numpy as np
import pytest

from synih.data.import_lerobot import FKSource, LeRobotImportConfig, PoseSource, import_lerobot, main
from synih.data.validate import validate_dataset
from synih.geometry import invert_se3, look_at, make_se3, quat_xyzw_to_matrix, relative_pose
from synih.images import resize_image

FPS = 10
LENGTHS = (4, 3, 5)  # frames per episode
AV_HW, IH_HW, SIZE = (48, 64), (32, 48), (24, 32)
AV_FILES = ((0, 1), (2,))  # episodes per agent-view mp4 (file-000, file-001)
IH_MISSING = (1, 1)  # (episode, frame) absent from the in-hand video: a dropped camera frame
JITTER = {(2, 1): 0.003, (2, 3): 0.003}  # parquet timestamps 3 ms off their video frames
AV_KEY, IH_KEY = "observation.images.front", "observation.images.wrist"
STATE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw", "j1", "j2", "j3", "gripper"]

ARM_XML = """<mujoco model="arm">
  <worldbody>
    <body name="link1" pos="0 0 0.1">
      <joint name="j1" type="hinge" axis="0 0 1"/>
      <geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.3"/>
      <body name="link2" pos="0 0 0.3">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <geom type="capsule" size="0.02" fromto="0 0 0 0.25 0 0"/>
        <body name="link3" pos="0.25 0 0">
          <joint name="j3" type="hinge" axis="0 1 0"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0.1 0 0"/>
          <body name="gripper" pos="0.1 0 0" quat="0 1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def rot(axis, rad):
    q = np.append(np.sin(rad / 2) * np.asarray(axis, dtype=np.float64), np.cos(rad / 2))
    return quat_xyzw_to_matrix(q)


def trans(x, y, z):
    return make_se3(np.eye(3), np.array([x, y, z], dtype=np.float64))


def joints(g):
    """Joint angles (rad) at global frame g."""
    return np.array([0.2 + 0.05 * g, 0.3 - 0.02 * g, -0.5 + 0.03 * g])


def gripper_pose(g):
    """T_W->gripper of ARM_XML at frame g, by hand (independent of MuJoCo)."""
    q1, q2, q3 = joints(g)
    return (trans(0, 0, 0.1) @ make_se3(rot([0, 0, 1], q1), np.zeros(3)) @ trans(0, 0, 0.3)
            @ make_se3(rot([0, 1, 0], q2), np.zeros(3)) @ trans(0.25, 0, 0) @ make_se3(rot([0, 1, 0], q3), np.zeros(3))
            @ trans(0.1, 0, 0) @ make_se3(rot([1, 0, 0], np.pi), np.zeros(3)))




T_W_AV = look_at(np.array([1.2, 0.1, 1.0]), [0.2, 0.0, 0.3])
T_G_IH = make_se3(rot([1, 0, 0], 0.15) @ rot([0, 0, 1], np.pi / 2), np.array([0.0, 0.05, 0.03]))
K_IH_INFO = [[30.0, 0.0, 23.5], [0.0, 30.0, 15.5], [0.0, 0.0, 1.0]]  # at IH_HW, in info.json
K_AV_CALIB = {"fx": 80.0, "fy": 80.0, "cx": 63.5, "cy": 47.5, "size": [96, 128]}  # measured at 2x AV_HW


def expected_T_av_ih(g):
    return invert_se3(T_W_AV) @ gripper_pose(g) @ T_G_IH


def image(cam, g):
    """A smooth, per-frame distinct RGB image (codec friendly)."""
    h, w = AV_HW if cam == "av" else IH_HW
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    phase = 0.45 * g + (0.0 if cam == "av" else 2.0)  # 12 frames: all distinct (< 2 pi)
    img = [128 + 90 * np.sin(2 * np.pi * (x / w + c * y / (3 * h)) + phase + 2.1 * c) for c in range(3)]
    return np.stack(img, -1).round().astype(np.uint8)


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def write_mp4(path, frames, hw):
    """frames: [(slot, image)], slot = frame position in the file at FPS (gaps allowed)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=FPS, options={"crf": "12", "bf": "2"})
        s.width, s.height, s.pix_fmt = hw[1], hw[0], "yuv420p"
        for slot, img in frames:
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = slot, Fraction(1, FPS)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_dataset(root):
    """The LeRobot v3 dataset: episodes LENGTHS, data in two parquet files, videos as AV_FILES
    (agent view) and one in-hand file with every episode."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    starts = np.cumsum((0,) + LENGTHS)
    vec = lambda rows: pa.array(rows, type=pa.list_(pa.float32()))  # noqa: E731
    episodes, data_files = [], (((0, 1), 0), ((2,), 1))
    for eps, file in data_files:
        cols = {k: [] for k in ("index", "episode_index", "frame_index", "timestamp", "task_index", "state", "ee", "action")}
        for e in eps:
            for k in range(LENGTHS[e]):
                g = int(starts[e] + k)
                T = gripper_pose(g)
                from scipy.spatial.transform import Rotation

                q = Rotation.from_matrix(T[:3, :3]).as_quat()
                cols["index"].append(g)
                cols["episode_index"].append(e)
                cols["frame_index"].append(k)
                cols["timestamp"].append(k / FPS + JITTER.get((e, k), 0.0))
                cols["task_index"].append(0)
                cols["state"].append([*T[:3, 3], *q, *np.rad2deg(joints(g)), 0.04 - 0.002 * g])
                cols["ee"].append([*T[:3, 3], q[3], *q[:3]])  # w x y z
                cols["action"].append([0.1 * g] * 4)
            episodes.append({"episode_index": e, "tasks": ["pick"], "length": LENGTHS[e], "data/chunk_index": 0,
                             "data/file_index": file, "dataset_from_index": int(starts[e]),
                             "dataset_to_index": int(starts[e + 1])})
        table = pa.table({"index": pa.array(cols["index"], pa.int64()),
                          "episode_index": pa.array(cols["episode_index"], pa.int64()),
                          "frame_index": pa.array(cols["frame_index"], pa.int64()),
                          "timestamp": pa.array(cols["timestamp"], pa.float32()),
                          "task_index": pa.array(cols["task_index"], pa.int64()),
                          "observation.state": vec(cols["state"]), "observation.ee_pose": vec(cols["ee"]),
                          "action": vec(cols["action"])})
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/file-{file:03d}.parquet")

    def video_meta(key, files):
        for file, eps in enumerate(files):
            t = 0.0
            for e in eps:
                episodes[e].update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file,
                                    f"videos/{key}/from_timestamp": t, f"videos/{key}/to_timestamp": t + LENGTHS[e] / FPS})
                t += LENGTHS[e] / FPS

    for file, eps in enumerate(AV_FILES):
        slots = [int(sum(LENGTHS[x] for x in eps[:i])) + k for i, e in enumerate(eps) for k in range(LENGTHS[e])]
        gs = [int(starts[e]) + k for e in eps for k in range(LENGTHS[e])]
        write_mp4(root / f"videos/{AV_KEY}/chunk-000/file-{file:03d}.mp4", [(s, image("av", g)) for s, g in zip(slots, gs)], AV_HW)
    ih = [(int(starts[e]) + k, image("ih", int(starts[e]) + k)) for e in range(3) for k in range(LENGTHS[e]) if (e, k) != IH_MISSING]
    write_mp4(root / f"videos/{IH_KEY}/chunk-000/file-000.mp4", ih, IH_HW)
    video_meta(AV_KEY, AV_FILES)
    video_meta(IH_KEY, ((0, 1, 2),))
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), root / "meta/episodes/chunk-000/file-000.parquet")

    def cam(hw, extra=None):
        return {"dtype": "video", "shape": [*hw, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": hw[0], "video.width": hw[1], "video.codec": "h264", "video.pix_fmt": "yuv420p",
                         "video.fps": FPS, **(extra or {})}}

    info = {"codebase_version": "v3.0", "robot_type": "toy_arm", "total_episodes": 3, "total_frames": int(starts[-1]),
            "total_tasks": 1, "chunks_size": 1000, "fps": FPS, "splits": {"train": "0:3"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {AV_KEY: cam(AV_HW), IH_KEY: cam(IH_HW, {"intrinsics": K_IH_INFO}),
                         "observation.state": {"dtype": "float32", "shape": [11], "names": STATE_NAMES},
                         "observation.ee_pose": {"dtype": "float32", "shape": [7], "names": None},
                         "action": {"dtype": "float32", "shape": [4], "names": None},
                         **{k: {"dtype": "int64", "shape": [1], "names": None}
                            for k in ("index", "episode_index", "frame_index", "task_index")},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None}}}
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    (root / "arm.xml").write_text(ARM_XML)
    return starts


def write_calib(path, K_av=True):
    from scipy.spatial.transform import Rotation

    c = {"T_gripper_ih": {"position": T_G_IH[:3, 3].tolist(), "quaternion_xyzw": Rotation.from_matrix(T_G_IH[:3, :3]).as_quat().tolist()},
         "T_av_ih_t0": expected_T_av_ih(0).tolist()}
    if K_av:
        c["K_av"] = K_AV_CALIB
    path.write_text(json.dumps(c))
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    starts = write_dataset(root)
    return root, starts, write_calib(root / "calib.json")


def kept_frames(starts, tolerant=True):
    """{episode: [(frame, global index)]} the importer must keep."""
    return {e: [(k, int(starts[e]) + k) for k in range(LENGTHS[e])
                if (e, k) != IH_MISSING and (tolerant or (e, k) not in JITTER)] for e in range(3)}


def check_file(out, starts, kept):
    assert validate_dataset(out)["num_samples"] == {f"demo_{e}": len(kept[e]) for e in range(3)}
    with h5py.File(out, "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["env_kwargs"]["source"] == "lerobot"
        for e in range(3):
            g = f[f"data/demo_{e}"]
            gs = [x for _, x in kept[e]]
            np.testing.assert_array_equal(g.attrs["frame_index"], [k for k, _ in kept[e]])
            ext_av, ext_ih = g["obs/agentview_extrinsic"][()].astype(np.float64), g["obs/robot0_eye_in_hand_extrinsic"][()].astype(np.float64)
            np.testing.assert_allclose(relative_pose(ext_av, ext_ih), np.stack([expected_T_av_ih(x) for x in gs]), atol=2e-5)
            np.testing.assert_allclose(ext_av[0], T_W_AV, atol=2e-5)
            np.testing.assert_allclose(g["obs/robot0_eef_pos"][()], [gripper_pose(x)[:3, 3] for x in gs], atol=1e-5)
            np.testing.assert_allclose(g["obs/robot0_gripper_qpos"][:, 0], [0.04 - 0.002 * x for x in gs], atol=1e-6)
            for cam, name in (("av", "agentview"), ("ih", "robot0_eye_in_hand")):
                imgs = g[f"obs/{name}_image"][()]
                assert imgs.shape == (len(gs),) + SIZE + (3,)
                refs = [resize_image(image(cam, x), SIZE) for x in range(int(starts[-1]))]
                for img, x in zip(imgs, gs):
                    scores = [psnr(img, r) for r in refs]
                    wrong = max(v for i, v in enumerate(scores) if i != x)  # the same camera's other frames
                    assert scores[x] > 30 > wrong, (cam, e, x, scores[x], wrong)
        K_av, K_ih = f["data/demo_0/obs/agentview_intrinsic"][0], f["data/demo_0/obs/robot0_eye_in_hand_intrinsic"][0]
        np.testing.assert_allclose(K_av[[0, 1, 0, 1], [0, 1, 2, 2]], [20.0, 20.0, 15.5, 11.5], rtol=1e-6)
        sx, sy = SIZE[1] / IH_HW[1], SIZE[0] / IH_HW[0]
        np.testing.assert_allclose(K_ih[[0, 1, 0, 1], [0, 1, 2, 2]], [30 * sx, 30 * sy, 24 * sx - 0.5, 16 * sy - 0.5], rtol=1e-6)


@pytest.mark.parametrize("pose_args", [
    ["--pose-key", "observation.state", "--pose-names", "x", "y", "z", "qx", "qy", "qz", "qw"],
    ["--pose-key", "observation.ee_pose", "--pose-index", "0", "--quat-order", "wxyz"],
], ids=["state-names-xyzw", "ee-pose-wxyz"])
def test_pose_feature_import(tmp_path, dataset, pose_args, capsys):
    root, starts, calib = dataset
    out = tmp_path / "demos.hdf5"
    assert main([str(root), "--out", str(out), "--calibration", str(calib), "--av-key", AV_KEY, "--ih-key", IH_KEY,
                 *pose_args, "--gripper-key", "observation.state", "--gripper-names", "gripper",
                 "--size", *map(str, SIZE), "--tolerance-ms", "10"]) == 0
    printed = capsys.readouterr().out
    assert "episode 1 -> demo_1: kept 2/3 frames, dropped 1" in printed and "{'av': 0, 'ih': 1}" in printed
    check_file(out, starts, kept_frames(starts))


def test_forward_kinematics_import(tmp_path, dataset):
    root, starts, calib = dataset
    out = tmp_path / "demos.hdf5"
    cfg = LeRobotImportConfig(AV_KEY, IH_KEY, fk=FKSource(root / "arm.xml", "observation.state", "gripper", units="deg"),
                              size=SIZE, tolerance_ms=10.0, gripper_names=("gripper",))
    reports = import_lerobot(root, calib, out, cfg)
    assert [r["kept"] for r in reports] == [4, 2, 5]
    check_file(out, starts, kept_frames(starts))


def test_tolerance_drops_and_reports_frames(tmp_path, dataset):
    root, starts, calib = dataset
    pose = PoseSource("observation.state", index=0)
    # the default 0.1 ms (LeRobot's) rejects the two frames whose timestamps are 3 ms off
    reports = import_lerobot(root, calib, tmp_path / "a.hdf5", LeRobotImportConfig(AV_KEY, IH_KEY, pose, size=SIZE,
                                                                                   gripper_names=("gripper",)))
    assert [(r["kept"], r["dropped"]) for r in reports] == [(4, 0), (2, 1), (3, 2)]
    assert reports[2]["dropped_by_camera"] == {"av": 2, "ih": 2} and reports[1]["dropped_by_camera"] == {"av": 0, "ih": 1}
    check_file(tmp_path / "a.hdf5", starts, kept_frames(starts, tolerant=False))
    with pytest.raises(ValueError, match=r"episode 0: [01] of 4 frames have both camera frames within 1e-06 ms") as e:
        import_lerobot(root, calib, tmp_path / "b.hdf5", LeRobotImportConfig(AV_KEY, IH_KEY, pose, size=SIZE, tolerance_ms=1e-6,
                                                                             episodes=(0,)))
    assert "\n" not in str(e.value) and not (tmp_path / "b.hdf5").exists()


@pytest.mark.parametrize("kwargs, match", [
    ({}, r"no gripper pose given: pass --pose-key FEATURE .* or --mjcf ROBOT.xml --joint-key FEATURE --body NAME"),
    ({"pose": PoseSource("observation.ee_pos")}, r"feature 'observation.ee_pos' \(--pose-key\) not in the dataset"),
    ({"pose": PoseSource("observation.state", index=5)}, r"entries 5..11 of feature 'observation.state', which has 11 values"),
    ({"pose": PoseSource("observation.state", index=4)}, r"frame 0: quaternion .* expected a unit quaternion"),
    ({"pose": PoseSource("observation.state", names=("x", "y", "z", "qx", "qy", "qz", "w"))},
     r"--pose-names/--pose-index: 'w' is not an entry of feature 'observation.state'"),
    ({"fk": FKSource("arm.xml", "observation.state", "hand")}, r"no body or site 'hand' \(--body\)"),
    ({"pose": PoseSource("observation.state"), "av_key": "observation.images.top"},
     r"feature 'observation.images.top' \(--av-key\) not in the dataset"),
    ({"pose": PoseSource("observation.state"), "calib_K": False}, r"no intrinsics for camera 'observation.images.front': add K_av"),
])
def test_missing_inputs_one_line_errors(tmp_path, dataset, kwargs, match):
    root, _, calib = dataset
    kwargs = dict(kwargs)
    if "fk" in kwargs:
        kwargs["fk"] = FKSource(root / kwargs["fk"].mjcf, kwargs["fk"].joint_key, kwargs["fk"].body)
    if not kwargs.pop("calib_K", True):
        calib = write_calib(tmp_path / "calib.json", K_av=False)
    cfg = LeRobotImportConfig(kwargs.pop("av_key", AV_KEY), IH_KEY, size=SIZE, episodes=(0,), **kwargs)
    with pytest.raises(ValueError, match=match) as e:
        import_lerobot(root, calib, tmp_path / "out.hdf5", cfg)
    assert "\n" not in str(e.value) and not (tmp_path / "out.hdf5").exists()


def _agent_views(out):
    with h5py.File(out, "r") as f:
        return [f[f"data/{n}/obs/agentview_extrinsic"][0].astype(np.float64) for n in sorted(f["data"])]


def test_a_subset_or_an_extension_keeps_the_fixed_camera_where_it_is(tmp_path, dataset, capsys):
    """T_av_ih_t0 was measured at episode 0's first frame: importing episodes 1, 2 names it with
    t0_episode; extending a file keeps the file's camera; a calibration that moves it is refused."""
    root, _, calib = dataset
    pose = PoseSource("observation.state", index=0)
    cfg = lambda eps: LeRobotImportConfig(AV_KEY, IH_KEY, pose, size=SIZE, tolerance_ms=10.0, episodes=eps)  # noqa: E731
    guessed = import_lerobot(root, calib, tmp_path / "guess.hdf5", cfg((1, 2))) and _agent_views(tmp_path / "guess.hdf5")
    assert "taken as measured at the first frame of episode 1" in capsys.readouterr().err
    assert not np.allclose(guessed[0], T_W_AV, atol=1e-3)  # the guess is wrong here: hence t0_episode
    named = tmp_path / "named.json"
    named.write_text(json.dumps({**json.loads(calib.read_text()), "t0_episode": 0}))
    import_lerobot(root, named, tmp_path / "subset.hdf5", cfg((1, 2)))
    assert all(np.allclose(T, T_W_AV, atol=2e-5) for T in _agent_views(tmp_path / "subset.hdf5"))
    out = tmp_path / "grown.hdf5"
    import_lerobot(root, calib, out, cfg((0,)))
    import_lerobot(root, calib, out, cfg((1, 2)), extend=True)  # no t0_episode: the file's camera is kept
    assert len(_agent_views(out)) == 3 and all(np.allclose(T, T_W_AV, atol=2e-5) for T in _agent_views(out))
    before = out.read_bytes()
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps({**json.loads(calib.read_text()), "t0_episode": 1}))  # measured elsewhere: moves it
    with pytest.raises(ValueError, match=r"places the agent-view camera .* cm .* from where .*grown.hdf5 has it") as e:
        import_lerobot(root, moved, out, cfg((2,)), extend=True)
    assert "\n" not in str(e.value) and out.read_bytes() == before
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**json.loads(calib.read_text()), "t0_episode": 9}))
    with pytest.raises(ValueError, match="t0_episode 9 is not an episode"):
        import_lerobot(root, bad, tmp_path / "x.hdf5", cfg((1,)))
