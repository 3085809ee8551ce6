"""Calibration loading/reprojection and ROS bag import on a small bag written here with rosbags."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from synih.data.calibration import load_calibration, project, reprojection_error
from synih.data.import_bag import ImportConfig, Topics, import_bags, main
from synih.data.validate import validate_dataset
from synih.geometry import invert_se3, look_at, make_se3, quat_xyzw_to_matrix, relative_pose

N_FRAMES = 12
GAP = (5, 6)  # in-hand frames missing from the bag
SIZE = (12, 16)


def rot(axis, deg):
    a = np.deg2rad(deg) / 2
    q = np.append(np.sin(a) * np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis), np.cos(a))
    return quat_xyzw_to_matrix(q)




T_W_AV = look_at(np.array([1.2, 0.1, 1.0]), [0.1, 0.0, 0.2])
T_G_IH = make_se3(rot([1, 0, 0], 8.0) @ rot([0, 0, 1], 90.0), np.array([0.0, 0.06, 0.03]))
K_AV = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])  # 24 x 32 agent-view images
K_IH = np.array([[30.0, 0, 19.5], [0, 31.0, 14.5], [0, 0, 1]])  # 30 x 40 in-hand images


def gripper_pose(k):
    """World->gripper at frame k: pointing down, moving 1 cm / frame, yawing 3 deg / frame."""
    R = rot([0, 0, 1], 3.0 * k) @ rot([1, 0, 0], 180.0)
    return make_se3(R, np.array([0.1 + 0.01 * k, -0.005 * k, 0.4 - 0.004 * k]))


def matrix_to_quat(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def depth_mm(k, hw=(24, 32)):
    """The agent camera's depth at frame k in millimetres: a ramp along x, a hole (0) at (1, 1)."""
    d = 500 + 10 * k + np.arange(hw[1])[None, :].repeat(hw[0], 0)
    d[1, 1] = 0
    return d


def write_bag(path, av_t, ih_t, pose_t, ros1=False, depth: tuple[str, tuple[int, int]] | None = None):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(t):
        return Header(stamp=Time(sec=int(t // 1_000_000_000), nanosec=int(t % 1_000_000_000)), frame_id="")

    def image(t, k, hw, enc, rgb):
        px = np.zeros(hw + (3,), np.uint8) + np.array(rgb, np.uint8)
        px = px[..., ::-1] if enc == "bgr8" else px
        return T["sensor_msgs/msg/Image"](header=header(t), height=hw[0], width=hw[1], encoding=enc, is_bigendian=0,
                                          step=3 * hw[1], data=np.ascontiguousarray(px).ravel())

    def depth_image(t, k, enc, hw):
        d = depth_mm(k, hw)
        px = d.astype(">u2") if enc == "16UC1" else (d * 1e-3).astype("<f4")  # big-endian millimetres, or metres
        return T["sensor_msgs/msg/Image"](header=header(t), height=hw[0], width=hw[1], encoding=enc,
                                          is_bigendian=int(enc == "16UC1"), step=px.dtype.itemsize * hw[1],
                                          data=np.ascontiguousarray(px).view(np.uint8).ravel())

    def info(t, K, hw):
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T["sensor_msgs/msg/CameraInfo"](header=header(t), height=hw[0], width=hw[1], distortion_model="plumb_bob",
                                               d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(), p=np.zeros(12),
                                               binning_x=0, binning_y=0, roi=roi)

    def pose(t, Tm):
        q = matrix_to_quat(Tm[:3, :3])
        P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=Tm[0, 3], y=Tm[1, 3], z=Tm[2, 3]),
                                        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        return T["geometry_msgs/msg/PoseStamped"](header=header(t), pose=P)

    def joints(t, q):
        return T["sensor_msgs/msg/JointState"](header=header(t), name=["finger"], position=np.array([q]),
                                               velocity=np.zeros(1), effort=np.zeros(1))

    msgs = [("/agentview/camera_info", "sensor_msgs/msg/CameraInfo", av_t[0], info(av_t[0], K_AV, (24, 32))),
            ("/in_hand/camera_info", "sensor_msgs/msg/CameraInfo", av_t[0], info(av_t[0], K_IH, (30, 40)))]
    for k, t in enumerate(av_t):
        msgs.append(("/agentview/image_raw", "sensor_msgs/msg/Image", t, image(t, k, (24, 32), "rgb8", (10 * k, 50, 200))))
        msgs.append(("/gripper/joint_states", "sensor_msgs/msg/JointState", t, joints(t, 0.04 - 0.003 * k)))
        if depth is not None:
            msgs.append(("/agentview/depth", "sensor_msgs/msg/Image", t, depth_image(t, k, *depth)))
    for k, t in ih_t.items():
        msgs.append(("/in_hand/image_raw", "sensor_msgs/msg/Image", t, image(t, k, (30, 40), "bgr8", (10 * k, 60, 100))))
    for k, t in enumerate(pose_t):
        msgs.append(("/gripper/pose", "geometry_msgs/msg/PoseStamped", t, pose(t, gripper_pose(k))))
    msgs.sort(key=lambda m: m[2])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9)
    with writer:
        conns = {}
        for topic, typ, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=ts)
            data = ts.serialize_ros1(msg, typ) if ros1 else ts.serialize_cdr(msg, typ)
            writer.write(conns[topic], int(t), data)


@pytest.fixture(scope="module")
def stamps():
    rng = np.random.default_rng(0)
    base = 1_000_000_000 + np.arange(N_FRAMES) * 100_000_000  # 10 Hz from t = 1 s
    jit = lambda: rng.integers(-3_000_000, 3_000_001, N_FRAMES)  # noqa: E731  +-3 ms
    av_t, ih_t, pose_t = base + jit(), base + jit(), base + jit()
    return av_t, {k: int(t) for k, t in enumerate(ih_t) if k not in GAP}, pose_t


def write_calib(path, T_av_ih_t0):
    q = matrix_to_quat(T_G_IH[:3, :3])
    path.write_text(json.dumps({"T_gripper_ih": {"position": T_G_IH[:3, 3].tolist(), "quaternion_xyzw": q.tolist()},
                                "T_av_ih_t0": T_av_ih_t0.tolist()}))
    return path


def expected_T_av_ih(k):
    return invert_se3(T_W_AV) @ gripper_pose(k) @ T_G_IH


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
def test_import_bag_calibration_chain_and_sync(tmp_path, stamps, ros1, capsys):
    av_t, ih_t, pose_t = stamps
    bag = tmp_path / ("demo.bag" if ros1 else "demo")
    write_bag(bag, av_t, ih_t, pose_t, ros1=ros1)
    calib = write_calib(tmp_path / "calib.json", expected_T_av_ih(0))
    out = tmp_path / "demos.hdf5"
    assert main([str(bag), "--calib", str(calib), "--out", str(out), "--tolerance-ms", "20",
                 "--size", str(SIZE[0]), str(SIZE[1])]) == 0
    printed = capsys.readouterr().out
    assert f"kept {N_FRAMES - len(GAP)}/{N_FRAMES}" in printed and "'ih_image': 2" in printed

    kept = [k for k in range(N_FRAMES) if k not in GAP]
    assert validate_dataset(out)["num_samples"] == {"demo_0": len(kept)}  # our own reader accepts it
    with h5py.File(out, "r") as f:
        g = f["data/demo_0"]
        assert int(g.attrs["num_samples"]) == len(kept)
        assert json.loads(f["data"].attrs["env_args"])["env_kwargs"]["bags"] == [str(bag)]
        ext_av, ext_ih = g["obs/agentview_extrinsic"][()], g["obs/robot0_eye_in_hand_extrinsic"][()]
        rel = relative_pose(ext_av.astype(np.float64), ext_ih.astype(np.float64))
        np.testing.assert_allclose(rel, np.stack([expected_T_av_ih(k) for k in kept]), atol=1e-6)
        np.testing.assert_allclose(ext_av[0], T_W_AV, atol=1e-6)
        av_img, ih_img = g["obs/agentview_image"][()], g["obs/robot0_eye_in_hand_image"][()]
        assert av_img.shape == ih_img.shape == (len(kept),) + SIZE + (3,)
        # each kept agent-view frame is paired with the in-hand image of the same frame; bgr8 -> RGB
        np.testing.assert_array_equal(ih_img[:, 0, 0], [[10 * k, 60, 100] for k in kept])
        np.testing.assert_array_equal(av_img[:, 0, 0], [[10 * k, 50, 200] for k in kept])
        K_ih = g["obs/robot0_eye_in_hand_intrinsic"][0]
        np.testing.assert_allclose(K_ih[[0, 1], [0, 1]], [30.0 * 16 / 40, 31.0 * 12 / 30], rtol=1e-6)
        np.testing.assert_allclose(K_ih[:2, 2], [(19.5 + 0.5) * 16 / 40 - 0.5, (14.5 + 0.5) * 12 / 30 - 0.5], rtol=1e-6)
        np.testing.assert_allclose(g["obs/robot0_eef_pos"][()], [gripper_pose(k)[:3, 3] for k in kept], atol=1e-6)
        actions = g["actions"][()]
        assert actions.shape == (len(kept), 4) and np.abs(actions).max() <= 1.0
        dpos = np.diff([gripper_pose(k)[:3, 3] for k in kept], axis=0) / 0.05
        np.testing.assert_allclose(actions[:-1, :3], dpos, atol=1e-6)
        qpos = g["obs/robot0_gripper_qpos"][()]
        np.testing.assert_allclose(qpos[:, 0], [0.04 - 0.003 * k for k in kept], atol=1e-6)
        np.testing.assert_allclose(qpos[:, 1], -qpos[:, 0])


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_import_bag_stores_the_agent_cameras_depth_in_metres(tmp_path, stamps, encoding):
    """The agent camera's depth (millimetres big-endian, or metres) is stored in metres beside its
    image, resized by nearest neighbour (each pixel the reading at its centre; a hole stays 0)."""
    av_t, ih_t, pose_t = stamps
    write_bag(tmp_path / "bag", av_t, ih_t, pose_t, depth=(encoding, (24, 32)))
    calib = write_calib(tmp_path / "calib.json", expected_T_av_ih(0))
    out = tmp_path / "demos.hdf5"
    assert main([str(tmp_path / "bag"), "--calib", str(calib), "--out", str(out), "--size", str(SIZE[0]), str(SIZE[1]),
                 "--av-depth-topic", "/agentview/depth"]) == 0
    validate_dataset(out)
    kept = [k for k in range(N_FRAMES) if k not in GAP]
    with h5py.File(out, "r") as f:
        depth = f["data/demo_0/obs/agentview_depth"][()]
    assert depth.shape == (len(kept), *SIZE, 1) and depth.dtype == np.float32
    expected = np.stack([depth_mm(k)[1::2, 1::2] for k in kept]) * 1e-3  # 24x32 -> 12x16: the centre readings
    np.testing.assert_allclose(depth[..., 0], expected, rtol=1e-6)
    assert (depth[:, 0, 0] == 0).all()  # the hole: no reading, not an average with its neighbours

    write_bag(tmp_path / "other", av_t, ih_t, pose_t, depth=(encoding, (12, 16)))
    with pytest.raises(ValueError, match="depth 12x16, but the agent view is 24x32; expected the depth registered") as e:
        import_bags([tmp_path / "other"], calib, tmp_path / "x.hdf5",
                    ImportConfig(Topics(av_depth="/agentview/depth"), size=SIZE))
    assert "\n" not in str(e.value) and not (tmp_path / "x.hdf5").exists()
    with pytest.raises(ValueError, match="depth encoding 'rgb8'"):
        import_bags([tmp_path / "bag"], calib, tmp_path / "x.hdf5", ImportConfig(Topics(av_depth="/agentview/image_raw"), size=SIZE))


def test_tight_tolerance_drops_everything_with_clear_error(tmp_path, stamps):
    av_t, ih_t, pose_t = stamps
    write_bag(tmp_path / "bag", av_t, ih_t, pose_t)
    calib = write_calib(tmp_path / "calib.json", expected_T_av_ih(0))
    cfg = ImportConfig(Topics(), size=SIZE, tolerance_ms=0.001)
    with pytest.raises(ValueError, match="within 0.001 ms; expected at least 2") as e:
        import_bags([tmp_path / "bag"], calib, tmp_path / "out.hdf5", cfg)
    assert "\n" not in str(e.value) and not (tmp_path / "out.hdf5").exists()
    with pytest.raises(ValueError, match="topic '/nope' \\(pose\\) not in the bag"):
        import_bags([tmp_path / "bag"], calib, tmp_path / "out.hdf5", ImportConfig(Topics(pose="/nope"), size=SIZE))


GOOD = {"T_gripper_ih": {"position": [0, 0.05, 0.02], "quaternion_xyzw": [0, 0, 0, 1]}, "T_av_ih_t0": np.eye(4).tolist()}
Q90Z = [0, 0, np.sqrt(0.5), np.sqrt(0.5)]  # 90 deg about z, x y z w


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_load_calibration_formats(tmp_path, suffix):
    import yaml

    p = tmp_path / f"c{suffix}"
    p.write_text(json.dumps(GOOD) if suffix == ".json" else yaml.safe_dump(GOOD))
    c = load_calibration(p)
    np.testing.assert_allclose(c.T_gripper_ih[:3, 3], [0, 0.05, 0.02])
    np.testing.assert_allclose(c.T_av_ih_t0, np.eye(4))


def test_quaternion_orders_name_the_same_rotation(tmp_path):
    a, b = tmp_path / "xyzw.json", tmp_path / "wxyz.json"
    a.write_text(json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0], "quaternion_xyzw": Q90Z}}))
    b.write_text(json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0], "quaternion_wxyz": Q90Z[3:] + Q90Z[:3]}}))
    Ra, Rb = (load_calibration(p).T_gripper_ih[:3, :3] for p in (a, b))
    np.testing.assert_allclose(Ra, Rb, atol=1e-12)
    np.testing.assert_allclose(Ra @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("content, match", [
    ("{not json", "file: not valid JSON"),
    (json.dumps({"T_gripper_ih": GOOD["T_gripper_ih"]}), "T_av_ih_t0: missing"),
    (json.dumps({**GOOD, "T_av_ih_t0": (2 * np.eye(4)).tolist()}), "rotation is not orthonormal"),
    (json.dumps({**GOOD, "T_av_ih_t0": np.eye(3).tolist()}), "T_av_ih_t0: expected a 4x4 matrix"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0], "quaternion_xyzw": [0, 0, 0, 1]}}),
     "T_gripper_ih.position: expected 3 numbers"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 1]}}),
     "T_gripper_ih.quaternion_xyzw: expected 4 numbers"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0], "quaternion_wxyz": [2, 0, 0, 0]}}),
     "T_gripper_ih.quaternion_wxyz: norm 2.0000"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0]}}), "T_gripper_ih: expected exactly one of"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 0, 0], "quaternion": [0, 0, 0, 1]}}),
     "T_gripper_ih.quaternion: order not stated"),
    (json.dumps({**GOOD, "T_gripper_ih": {"position": [0, 50, 20], "quaternion_xyzw": [0, 0, 0, 1]}}),
     "T_gripper_ih: translation of 53.9 m; expected metres"),
    ('{"T_gripper_ih": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}, "T_av_ih_t0": '
     + json.dumps(np.eye(4).tolist()) + ', "T_av_ih_t0": ' + json.dumps(np.eye(4).tolist()) + '}',
     "duplicate key 'T_av_ih_t0'"),
])
def test_bad_calibration_one_line_error(tmp_path, content, match):
    p = tmp_path / "calib.json"
    p.write_text(content)
    with pytest.raises(ValueError, match=match) as e:
        load_calibration(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_duplicate_yaml_key_is_refused(tmp_path):
    p = tmp_path / "calib.yaml"
    p.write_text("T_gripper_ih: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
                 "T_av_ih_t0: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
                 "T_gripper_ih: [[1,0,0,0.1],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    with pytest.raises(ValueError, match="duplicate key 'T_gripper_ih'") as e:
        load_calibration(p)
    assert "\n" not in str(e.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(ValueError, match="file: cannot be read"):
        load_calibration(tmp_path / "none.yaml")


def test_reprojection_error_zero_when_consistent_grows_when_perturbed():
    T_w_g = gripper_pose(2)
    point = np.array([0.13, -0.01, 0.1])  # on the table, below the gripper
    uv_av, uv_ih = project(point, K_AV, T_W_AV), project(point, K_IH, T_w_g @ T_G_IH)
    ok = reprojection_error(point, K_AV, T_W_AV, K_IH, T_w_g @ T_G_IH, uv_av, uv_ih)
    assert ok["max_px"] < 1e-9
    bad_T_g_ih = T_G_IH @ make_se3(rot([1, 0, 0], 2.0), np.array([0.005, 0.0, 0.0]))
    bad = reprojection_error(point, K_AV, T_W_AV, K_IH, T_w_g @ bad_T_g_ih, uv_av, uv_ih)
    assert bad["ih_px"] > 0.5 and bad["av_px"] < 1e-9
    with pytest.raises(ValueError, match="behind the camera"):
        project(np.array([0.13, -0.01, 0.9]), K_IH, T_w_g @ T_G_IH)
