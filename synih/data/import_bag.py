"""Import recorded teleoperation from ROS1/ROS2 bags (no ROS installation: the ``rosbags`` package)
into our demonstration schema (:mod:`synih.data.schema`), one demo per bag.

Read per bag: the agent-view and in-hand images (sensor_msgs/Image, rgb8 or bgr8), their
camera_info topics (K -> intrinsics, first message), the gripper pose (geometry_msgs/PoseStamped,
T_W->gripper in the robot's world/base frame) and optionally the gripper state
(sensor_msgs/JointState), and optionally the agent camera's depth registered to its colour image
(sensor_msgs/Image, 16UC1 millimetres or 32FC1 metres, e.g. a RealSense's aligned depth; stored in
metres, 0 where there is no reading, resized by nearest neighbour). Every agent-view frame is
matched by header timestamp to the nearest message of the other topics; a frame whose nearest in-hand image, pose or joint state is more than
``tolerance_ms`` away is dropped (counted per topic in the report).

Calibration chain (:mod:`synih.data.calibration`, :mod:`synih.geometry`): T_W->AV =
T_W->gripper(t0) @ T_gripper->IH @ inv(T_AV->IH(t0)) with t0 the first kept frame of the first bag
(the agent-view camera is fixed, so later bags reuse it); T_AV->IH(t) = inv(T_W->AV) @
T_W->gripper(t) @ T_gripper->IH. Written: agentview extrinsic = T_W->AV (every frame), in-hand
extrinsic = T_W->AV @ T_AV->IH(t), so ``relative_pose`` of the two gives T_AV->IH(t).
Images are resized (bilinear, antialiased) to ``size``; intrinsics are scaled to match.

Real data has no robosuite actions. We write ``actions[t]`` = [(p[t+1] - p[t]) / pos_scale (3),
g[t+1] (1)]: the next end-effector position delta in the world frame, divided by ``pos_scale``
(metres per unit action, 0.05 like robosuite's OSC ``output_max``), and the next gripper opening
normalized over the episode to [-1, 1] (0 without a joint-state topic); the last frame repeats
zero motion. ``states`` = the eef pose [x, y, z, qx, qy, qz, qw]; ``rewards`` 0 except 1 at the
last frame (teleoperated demos are taken as successful); ``model_file`` = "" (no MJCF: a real
scene cannot be replayed); ``env_args`` names the source bags.

CLI: ``python -m synih.data.import_bag BAG [BAG ...] --calib CALIB.yaml --out demos.hdf5``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from synih.data import schema
from synih.data.calibration import Calibration, load_calibration
from synih.data.hdf5 import DemoWriter
from synih.data.real_episode import check_import_settings, print_import_summary, real_episode, world_to_av_of
from synih.geometry import make_se3, quat_xyzw_to_matrix
from synih.images import no_reading_as_zero, resize_depth, resize_image

ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = {"16UC1": (np.uint16, 1e-3), "32FC1": (np.float32, 1.0)}  # dtype, metres per unit


@dataclass(frozen=True)
class Topics:
    """Topic names; ``joints=None`` (or "") imports without gripper state, ``av_depth=None``
    without the agent camera's depth."""

    av_image: str = "/agentview/image_raw"
    ih_image: str = "/in_hand/image_raw"
    av_info: str = "/agentview/camera_info"
    ih_info: str = "/in_hand/camera_info"
    pose: str = "/gripper/pose"
    joints: str | None = "/gripper/joint_states"
    av_depth: str | None = None


@dataclass(frozen=True)
class ImportConfig:
    """How to import. size: (H, W) of both stored images; tolerance_ms: max |dt| of a matched
    message; pos_scale: metres per unit position action; gripper_joints: JointState names forming
    the gripper qpos (empty: all positions; one joint q is stored as (q, -q) like two fingers)."""

    topics: Topics = field(default_factory=Topics)
    size: tuple[int, int] = (180, 320)
    tolerance_ms: float = 20.0
    pos_scale: float = 0.05
    gripper_joints: tuple[str, ...] = ()
    env_name: str = "real_robot"

    def __post_init__(self):
        check_import_settings(self.size, self.tolerance_ms, self.pos_scale)


def _stamp_ns(msg) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def image_to_rgb(msg, where: str) -> np.ndarray:
    """sensor_msgs/Image (rgb8 | bgr8, any row step) -> [H, W, 3] uint8 RGB."""
    if msg.encoding not in ENCODINGS:
        raise ValueError(f"{where}: image encoding {msg.encoding!r}, expected one of {ENCODINGS}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < 3 * w or data.size < h * step:
        raise ValueError(f"{where}: image data {data.size} bytes, expected {h} rows of step {step} >= {3 * w}")
    img = data[: h * step].reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    return np.array(img[..., ::-1] if msg.encoding == "bgr8" else img)  # a writable copy


def depth_to_metres(msg, where: str) -> np.ndarray:
    """sensor_msgs/Image depth (16UC1 mm | 32FC1 m, either byte order, any row step) -> [H, W]
    float32 metres, 0 where the camera has no reading (0 or non-finite)."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"{where}: depth encoding {msg.encoding!r}, expected one of {sorted(DEPTH_ENCODINGS)}")
    dtype, scale = DEPTH_ENCODINGS[msg.encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < dtype.itemsize * w or data.size < h * step:
        raise ValueError(f"{where}: depth data {data.size} bytes, expected {h} rows of step {step} >= {dtype.itemsize * w}")
    rows = data[: h * step].reshape(h, step)[:, : dtype.itemsize * w]
    depth = np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(np.float32) * np.float32(scale)
    return no_reading_as_zero(depth)


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from ``src_hw`` to ``dst_hw`` (OpenCV pixel centres at
    integers, matching ``align_corners=False``): f' = f s, c' = (c + 0.5) s - 0.5."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K = np.array(K, dtype=np.float64)
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return K


def _camera_info_K(msg, where: str) -> tuple[np.ndarray, tuple[int, int]]:
    k = getattr(msg, "k", None)
    k = getattr(msg, "K", None) if k is None else k
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
        raise ValueError(f"{where}: K = {K.ravel().tolist()} is not a pinhole matrix (fx, fy > 0, last row 0 0 1)")
    return K, (int(msg.height), int(msg.width))


def _pose_matrix(msg) -> np.ndarray:
    p, q = msg.pose.position, msg.pose.orientation
    return make_se3(quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w], dtype=np.float64)), np.array([p.x, p.y, p.z]))


def _gripper_qpos(msg, names: tuple[str, ...], where: str) -> np.ndarray:
    pos = np.asarray(msg.position, dtype=np.float64)
    if names:
        have = list(msg.name)
        missing = [n for n in names if n not in have]
        if missing:
            raise ValueError(f"{where}: joint {missing[0]!r} not in JointState names {have}")
        pos = pos[[have.index(n) for n in names]]
    if pos.size == 1:
        return np.array([pos[0], -pos[0]])
    if pos.size == 2:
        return pos
    raise ValueError(f"{where}: {pos.size} joint positions, expected 1 or 2 gripper joints (select them with gripper_joints)")


def read_bag(path, cfg: ImportConfig) -> dict:
    """Read the configured topics of one bag. Returns {topic role: (stamps int64 [N] sorted, values)}
    with images already resized, plus "av_K"/"ih_K" ((K [3, 3], camera_info (H, W))) and "src_hw"
    ({"av"|"ih": recorded image (H, W)})."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    t = cfg.topics
    roles = {"av_image": t.av_image, "ih_image": t.ih_image, "av_info": t.av_info, "ih_info": t.ih_info, "pose": t.pose}
    if t.joints:
        roles["joints"] = t.joints
    if t.av_depth:
        roles["av_depth"] = t.av_depth
    got: dict[str, list] = {r: [] for r in roles}
    src_hw: dict[str, tuple[int, int]] = {}
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            have = {c.topic for c in reader.connections}
            for role, topic in roles.items():
                if topic not in have:
                    raise ValueError(f"{path}: topic {topic!r} ({role}) not in the bag; it has {sorted(have)}")
            by_topic = {v: k for k, v in roles.items()}
            conns = [c for c in reader.connections if c.topic in by_topic]
            for conn, _, raw in reader.messages(connections=conns):
                role = by_topic[conn.topic]
                where = f"{path}: {conn.topic}"
                msg = reader.deserialize(raw, conn.msgtype)
                if role in ("av_image", "ih_image"):
                    img = image_to_rgb(msg, where)
                    hw = src_hw.setdefault(role[:2], img.shape[:2])
                    if img.shape[:2] != hw:
                        raise ValueError(f"{where}: image {img.shape[0]}x{img.shape[1]}, earlier ones are {hw[0]}x{hw[1]}")
                    value = resize_image(img, cfg.size)
                elif role in ("av_info", "ih_info"):
                    if got[role]:
                        continue
                    value = _camera_info_K(msg, where)
                elif role == "av_depth":
                    depth = depth_to_metres(msg, where)
                    hw = src_hw.setdefault("depth", depth.shape)
                    if depth.shape != hw:
                        raise ValueError(f"{where}: depth {depth.shape[0]}x{depth.shape[1]}, earlier ones are {hw[0]}x{hw[1]}")
                    value = resize_depth(depth, cfg.size)
                elif role == "pose":
                    value = _pose_matrix(msg)
                else:
                    value = _gripper_qpos(msg, cfg.gripper_joints, where)
                got[role].append((_stamp_ns(msg), value))
    except AnyReaderError as e:
        raise ValueError(f"{path}: not a readable ROS1/ROS2 bag ({' '.join(str(e).split())})")
    out = {}
    for role, items in got.items():
        if not items:
            raise ValueError(f"{path}: topic {roles[role]!r} ({role}) has no messages")
        items.sort(key=lambda x: x[0])
        out[role] = (np.array([s for s, _ in items], dtype=np.int64), [v for _, v in items])
    for cam in ("av", "ih"):
        out[f"{cam}_K"] = out.pop(f"{cam}_info")[1][0]
    if "depth" in src_hw and src_hw["depth"] != src_hw["av"]:
        d, a = src_hw["depth"], src_hw["av"]
        raise ValueError(f"{path}: {t.av_depth}: depth {d[0]}x{d[1]}, but the agent view is {a[0]}x{a[1]}; expected the "
                         "depth registered to the colour image (e.g. a RealSense's aligned_depth_to_color topic)")
    out["src_hw"] = src_hw
    return out


def nearest(stamps: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest stamp in sorted ``stamps`` [N] for each ``query`` [M], and |dt| (ns)."""
    j = np.clip(np.searchsorted(stamps, query), 1, max(len(stamps) - 1, 1))
    i = j - 1
    if len(stamps) == 1:
        return np.zeros(len(query), dtype=np.int64), np.abs(stamps[0] - query)
    pick = np.where(np.abs(stamps[j] - query) < np.abs(stamps[i] - query), j, i)
    return pick, np.abs(stamps[pick] - query)


def synchronize(av_stamps: np.ndarray, others: dict[str, np.ndarray], tolerance_ms: float):
    """Match each agent-view stamp to the nearest message of each other topic.

    Returns (keep [M] bool, {role: index [M]}, {role: frames dropped because of that topic})."""
    tol = int(round(tolerance_ms * 1e6))
    keep = np.ones(len(av_stamps), dtype=bool)
    idx, dropped = {}, {}
    for role, stamps in others.items():
        idx[role], dt = nearest(stamps, av_stamps)
        bad = dt > tol
        dropped[role] = int(bad.sum())
        keep &= ~bad
    return keep, idx, dropped


def _intrinsic_for(K_hw, image_hw_src, size, where):
    K, hw = K_hw
    if hw != image_hw_src:
        raise ValueError(f"{where}: camera_info is {hw[0]}x{hw[1]} but the images are {image_hw_src[0]}x{image_hw_src[1]}")
    return scale_intrinsics(K, hw, size)


def build_episode(data: dict, calib: Calibration, cfg: ImportConfig, T_w_av: np.ndarray | None = None,
                  source: str = "bag"):
    """Synchronized, calibrated :class:`Episode` from :func:`read_bag` output.

    Returns (episode, report, T_w_av); T_w_av is computed from the first kept frame when not given."""
    av_stamps = data["av_image"][0]
    others = {r: data[r][0] for r in ("ih_image", "pose", "joints", "av_depth") if r in data}
    keep, idx, dropped = synchronize(av_stamps, others, cfg.tolerance_ms)
    frames = np.flatnonzero(keep)
    report = {"source": source, "frames": int(len(av_stamps)), "kept": int(len(frames)),
              "dropped": int(len(av_stamps) - len(frames)), "dropped_by_topic": dropped}
    if len(frames) < 2:
        raise ValueError(f"{source}: {len(frames)} of {len(av_stamps)} agent-view frames have an in-hand image, pose"
                         f" (and joint state, depth) within {cfg.tolerance_ms} ms; expected at least 2 (dropped per topic: {dropped})")
    T_w_g = np.stack([data["pose"][1][i] for i in idx["pose"][frames]])
    av_img = np.stack([data["av_image"][1][i] for i in frames])
    ih_img = np.stack([data["ih_image"][1][i] for i in idx["ih_image"][frames]])
    K_av = _intrinsic_for(data["av_K"], data["src_hw"]["av"], cfg.size, f"{source}: {cfg.topics.av_info}")
    K_ih = _intrinsic_for(data["ih_K"], data["src_hw"]["ih"], cfg.size, f"{source}: {cfg.topics.ih_info}")
    qpos = np.stack([data["joints"][1][i] for i in idx["joints"][frames]]) if "joints" in data else None
    depth = np.stack([data["av_depth"][1][i] for i in idx["av_depth"][frames]]) if "av_depth" in data else None
    attrs = {"source_bag": source, "stamps_ns": av_stamps[frames], "dropped_frames": report["dropped"]}
    ep, T_w_av = real_episode(av_img, ih_img, T_w_g, qpos, K_av, K_ih, calib, T_w_av, cfg.pos_scale, source,
                              list(range(len(frames))), attrs, av_depth=depth)
    return ep, report, T_w_av


def import_bags(bags, calib, out, cfg: ImportConfig = ImportConfig(), extend: bool = False) -> list[dict]:
    """Import each bag as one demo of ``out`` (written atomically). ``calib``: a path or a
    :class:`Calibration`. T_W->AV comes from the first bag's first kept frame, or with ``extend`` from the
    file being extended (the camera is fixed). Returns one report per bag."""
    calib = calib if isinstance(calib, Calibration) else load_calibration(calib)
    bags = [Path(b) for b in bags]
    if not bags:
        raise ValueError("import_bags: expected at least one bag")
    env_kwargs = {"source": "rosbag", "bags": [str(b) for b in bags], "topics": dataclasses.asdict(cfg.topics),
                  "tolerance_ms": cfg.tolerance_ms, "image_size": list(cfg.size), "pos_scale": cfg.pos_scale}
    reports, T_w_av = [], world_to_av_of(out, extend)  # an extension keeps the file's camera
    with DemoWriter(out, schema.env_args(cfg.env_name, env_kwargs), extend=extend) as writer:
        for bag in bags:
            data = read_bag(bag, cfg)
            ep, report, T_w_av = build_episode(data, calib, cfg, T_w_av, source=str(bag))
            report["demo"] = writer.add(ep)
            reports.append(report)
    return reports


def main(argv=None) -> int:
    d, dt = ImportConfig(), Topics()
    p = argparse.ArgumentParser(prog="python -m synih.data.import_bag", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path, help="ROS1 .bag files or ROS2 bag directories, one demo each")
    p.add_argument("--calib", required=True, type=Path, help="YAML/JSON with T_gripper_ih and T_av_ih_t0")
    p.add_argument("--out", required=True, type=Path, help="demonstration file to write")
    p.add_argument("--tolerance-ms", type=float, default=d.tolerance_ms)
    p.add_argument("--size", type=int, nargs=2, default=list(d.size), metavar=("H", "W"))
    p.add_argument("--av-topic", default=dt.av_image)
    p.add_argument("--ih-topic", default=dt.ih_image)
    p.add_argument("--av-info-topic", default=dt.av_info)
    p.add_argument("--ih-info-topic", default=dt.ih_info)
    p.add_argument("--pose-topic", default=dt.pose)
    p.add_argument("--joints-topic", default=dt.joints, help='JointState topic of the gripper; "" for none')
    p.add_argument("--av-depth-topic", default=None, help="depth of the agent camera registered to its colour image "
                   "(16UC1 mm or 32FC1 m), for a synthesizer that reprojects the agent view; default: none")
    p.add_argument("--gripper-joints", nargs="*", default=[])
    p.add_argument("--pos-scale", type=float, default=d.pos_scale)
    p.add_argument("--env-name", default=d.env_name)
    p.add_argument("--extend", action="store_true", help="append to an existing --out")
    a = p.parse_args(argv)
    topics = Topics(a.av_topic, a.ih_topic, a.av_info_topic, a.ih_info_topic, a.pose_topic, a.joints_topic or None,
                    a.av_depth_topic or None)
    try:
        cfg = ImportConfig(topics, tuple(a.size), a.tolerance_ms, a.pos_scale, tuple(a.gripper_joints), a.env_name)
        reports = import_bags(a.bags, a.calib, a.out, cfg, extend=a.extend)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return print_import_summary(reports, a.out, cfg.tolerance_ms, "topic")


if __name__ == "__main__":
    raise SystemExit(main())
