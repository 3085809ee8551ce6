"""Real-robot camera calibration: load the two measured transforms and check them by reprojection.

The calibration file (YAML or JSON, chosen by suffix; ``.yml``/``.yaml`` or ``.json``) holds

    T_gripper_ih:  hand-eye calibration, the in-hand (wrist) camera in the gripper frame
    T_av_ih_t0:    the in-hand camera in the agent-view camera frame at the first imported frame

each either as a 4x4 matrix (list of 4 rows) or as ``{position: [x, y, z], quaternion_xyzw: [x, y, z, w]}``
(``quaternion_wxyz: [w, x, y, z]`` for MuJoCo/Eigen order: the order is always named, since both
are common and either reads as a valid rotation). Positions are metres: a translation over
:data:`MAX_TRANSLATION_M` is refused (millimetres, most likely), as is a key given twice.
Optionally ``K_av`` / ``K_ih``: camera intrinsics, a 3x3 matrix or ``{fx, fy, cx, cy[, size: [H, W]]}``
(used by :mod:`synih.data.import_lerobot` when the dataset has none), and ``t0_episode``: the
LeRobot episode at whose first frame ``T_av_ih_t0`` was measured (default: the first imported
frame), so that importing a subset of episodes still places the fixed camera where it was.
Camera frames use OpenCV axes (x right, y down, z forward), like every pose in our files.
:func:`synih.geometry.calibrate_world_to_av` turns them into T_W->AV (see :mod:`synih.data.import_bag`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from synih.geometry import check_se3, invert_se3, make_se3, quat_xyzw_to_matrix

CALIB_KEYS = ("T_gripper_ih", "T_av_ih_t0")
INTRINSICS_KEYS = ("K_av", "K_ih")  # optional: camera intrinsics (LeRobot imports)
QUAT_NORM_TOL = 1e-3
QUAT_KEYS = {"quaternion_xyzw": [0, 1, 2, 3], "quaternion_wxyz": [1, 2, 3, 0]}  # -> x, y, z, w
MAX_TRANSLATION_M = 5.0  # a wrist camera or an agent-view camera further than this: not metres


@dataclass(frozen=True)
class Calibration:
    """The two measured transforms, float64 [4, 4] SE(3), validated."""

    T_gripper_ih: np.ndarray
    T_av_ih_t0: np.ndarray
    t0_episode: int | None = None  # where T_av_ih_t0 was measured (LeRobot imports); None: the first imported frame

    def __post_init__(self):
        for k in CALIB_KEYS:
            check_se3(np.asarray(getattr(self, k), dtype=np.float64), k)


def _err(path, key: str, problem: str) -> ValueError:
    return ValueError(" ".join(f"{path}: {key}: {problem}".split()))


def _numbers(value, path, key: str, n: int) -> np.ndarray:
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _err(path, key, f"expected {n} numbers, got {value!r}")
    if x.shape != (n,):
        raise _err(path, key, f"expected {n} numbers, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise _err(path, key, "expected finite numbers, found NaN/inf")
    return x


def transform_from_value(value, path, key: str) -> np.ndarray:
    """A 4x4 matrix or ``{position [3], quaternion_xyzw | quaternion_wxyz [4]}`` -> validated float64 [4, 4]."""
    if isinstance(value, dict):
        if "quaternion" in value:
            raise _err(path, f"{key}.quaternion", "order not stated: write quaternion_xyzw (x, y, z, w: ROS, scipy)"
                       " or quaternion_wxyz (w, x, y, z: MuJoCo, Eigen)")
        quat = [k for k in QUAT_KEYS if k in value]
        if "position" not in value or len(quat) != 1:
            what = "'position'" if "position" not in value else "exactly one of quaternion_xyzw / quaternion_wxyz"
            raise _err(path, key, f"expected {what} (a 4x4 matrix, or position [3] + quaternion_xyzw [4])")
        t = _numbers(value["position"], path, f"{key}.position", 3)
        q = _numbers(value[quat[0]], path, f"{key}.{quat[0]}", 4)
        if abs(np.linalg.norm(q) - 1.0) > QUAT_NORM_TOL:
            raise _err(path, f"{key}.{quat[0]}", f"norm {np.linalg.norm(q):.4f}, expected a unit quaternion")
        T = make_se3(quat_xyzw_to_matrix(q[QUAT_KEYS[quat[0]]]), t)
    else:
        try:
            T = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise _err(path, key, f"expected a 4x4 matrix or position + quaternion, got {value!r}")
        if T.shape != (4, 4):
            raise _err(path, key, f"expected a 4x4 matrix (or position + quaternion), got shape {T.shape}")
    try:
        check_se3(T, key)
    except ValueError as e:
        raise _err(path, "", str(e))
    dist = float(np.linalg.norm(T[:3, 3]))
    if dist > MAX_TRANSLATION_M:
        raise _err(path, key, f"translation of {dist:.3g} m; expected metres (at most {MAX_TRANSLATION_M:g} m:"
                   " millimetres?)")
    return T


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping key given twice (PyYAML keeps the last one)."""


def _unique_mapping(loader, node, deep=False):
    seen = set()
    for k, _ in node.value:
        key = loader.construct_object(k, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", k.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def _unique_json_object(pairs):
    keys = [k for k, _ in pairs]
    dup = next((k for k in keys if keys.count(k) > 1), None)
    if dup is not None:
        raise ValueError(f"duplicate key {dup!r}")
    return dict(pairs)


def _read_mapping(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as e:
        raise _err(path, "file", f"cannot be read ({e.strerror or type(e).__name__})")
    try:
        data = (json.loads(text, object_pairs_hook=_unique_json_object) if path.suffix.lower() == ".json"
                else yaml.load(text, Loader=_UniqueKeyLoader))
    except (ValueError, yaml.YAMLError) as e:
        first = " ".join(str(e).split())  # PyYAML's message spans lines (mark, context)
        raise _err(path, "file", f"not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} ({first})")
    if not isinstance(data, dict):
        raise _err(path, "file", f"expected a mapping with keys {list(CALIB_KEYS)}, got {type(data).__name__}")
    return data


def load_calibration(path) -> Calibration:
    """Read and validate a calibration file; any problem is a one-line ValueError naming file and key."""
    path = Path(path)
    data = _read_mapping(path)
    for k in CALIB_KEYS:
        if k not in data:
            raise _err(path, k, f"missing (expected keys {list(CALIB_KEYS)})")
    t0 = data.get("t0_episode")
    if t0 is not None and (isinstance(t0, bool) or not isinstance(t0, int) or t0 < 0):
        raise _err(path, "t0_episode", f"{t0!r}, expected a LeRobot episode index (an integer >= 0)")
    return Calibration(**{k: transform_from_value(data[k], path, k) for k in CALIB_KEYS}, t0_episode=t0)


def intrinsics_from_value(value, path, key: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    """A 3x3 pinhole matrix or ``{fx, fy, cx, cy[, size: [H, W]]}`` -> (K float64 [3, 3], the (H, W)
    the intrinsics refer to, or None: the images' own resolution)."""
    size = None
    if isinstance(value, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
        if missing:
            raise _err(path, key, f"missing {missing[0]!r} (expected a 3x3 matrix or {{fx, fy, cx, cy[, size: [H, W]]}})")
        fx, fy, cx, cy = (_numbers([value[k]], path, f"{key}.{k}", 1)[0] for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        if value.get("size") is not None:
            hw = _numbers(value["size"], path, f"{key}.size", 2)
            if (hw < 1).any() or (hw != np.round(hw)).any():
                raise _err(path, f"{key}.size", f"{hw.tolist()}, expected [H, W] positive integers")
            size = (int(hw[0]), int(hw[1]))
    else:
        try:
            K = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise _err(path, key, f"expected a 3x3 matrix or {{fx, fy, cx, cy}}, got {value!r}")
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise _err(path, key, f"expected a finite 3x3 matrix (or {{fx, fy, cx, cy}}), got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9:
        raise _err(path, key, f"{K.ravel().tolist()} is not a pinhole matrix (fx, fy > 0, last row 0 0 1)")
    return K, size


def load_intrinsics(path) -> dict[str, tuple[np.ndarray, tuple[int, int] | None]]:
    """Optional intrinsics entries of a calibration file: {key: (K, size)} for each of
    :data:`INTRINSICS_KEYS` present (``K_av``, ``K_ih``; format of :func:`intrinsics_from_value`)."""
    path = Path(path)
    data = _read_mapping(path)
    return {k: intrinsics_from_value(data[k], path, k) for k in INTRINSICS_KEYS if data.get(k) is not None}


def project(point_w, K, T_w_cam) -> np.ndarray:
    """Pixel (u, v) [..., 2] of world points [..., 3] in a pinhole camera K [3, 3] with
    camera-to-world pose T_w_cam [4, 4] (OpenCV axes). ValueError for points behind the camera."""
    p = np.asarray(point_w, dtype=np.float64)
    T_cam_w = invert_se3(np.asarray(T_w_cam, dtype=np.float64))
    pc = p @ T_cam_w[:3, :3].T + T_cam_w[:3, 3]
    if (pc[..., 2] <= 0).any():
        raise ValueError(f"project: point {p.tolist()} is behind the camera (z = {pc[..., 2].min():.4f} <= 0)")
    uvw = pc @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def reprojection_error(point_w, K_av, T_w_av, K_ih, T_w_ih, uv_av, uv_ih) -> dict:
    """Calibration check on a 3-D point seen in both cameras (e.g. a marker whose position in the
    robot frame is known): project ``point_w`` [3] (or [N, 3]) into each camera and compare with the
    observed pixels ``uv_av`` / ``uv_ih`` [2] (or [N, 2]).

    Returns {"av_px", "ih_px", "max_px"}: the mean pixel distances per camera and the worst single one.
    ~0 for a consistent calibration; grows with an error in T_W->AV or T_gripper->IH.
    """
    e_av = np.linalg.norm(project(point_w, K_av, T_w_av) - np.asarray(uv_av, dtype=np.float64), axis=-1)
    e_ih = np.linalg.norm(project(point_w, K_ih, T_w_ih) - np.asarray(uv_ih, dtype=np.float64), axis=-1)
    return {"av_px": float(np.mean(e_av)), "ih_px": float(np.mean(e_ih)), "max_px": float(max(e_av.max(), e_ih.max()))}


__all__ = ["CALIB_KEYS", "INTRINSICS_KEYS", "Calibration", "intrinsics_from_value", "load_calibration",
           "load_intrinsics", "project", "reprojection_error", "transform_from_value"]
