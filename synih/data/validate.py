"""Validation of demonstration files: the first problem becomes a one-line :class:`DatasetError`
naming the file, the demo and the key, instead of a shape error deep inside training.

Checks keys, per-frame shapes, dtypes, one N per demo, unique demo numbers, actions in [-1, 1],
finite values, SE(3) camera poses with orthonormal rotations, pinhole intrinsics, masks naming
existing demos with disjoint train / valid splits, the optional agent-view depth (float, the agent
view's size; a reading <= 0 or non-finite counts as none), and that every image and depth dataset
can be read to its last frame (catches truncated files). Images and depth are not read whole: a
big file validates in the time it takes to read its low-dimensional arrays.
"""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

from synih.data import schema
from synih.geometry import check_se3

ACTION_TOL = 1e-6


class DatasetError(ValueError):
    """A demonstration file that does not follow the schema (one line: file, demo/key, problem)."""


def _one_line(msg) -> str:
    return " ".join(str(msg).split())


def dataset_error(path, where: str, problem: str) -> DatasetError:
    where = f"{where}: " if where else ""
    return DatasetError(_one_line(f"{os.fspath(path)}: {where}{problem}"))


def open_h5(path, mode: str = "r") -> h5py.File:
    """h5py.File, with a missing / corrupt / truncated / non-HDF5 file as a one-line DatasetError."""
    if mode == "r" and not os.path.exists(path):
        raise dataset_error(path, "", "no such file")
    try:
        return h5py.File(path, mode)
    except OSError as e:  # h5py reports bad signatures and truncation as OSError
        raise dataset_error(path, "", f"not a readable HDF5 file ({str(e).splitlines()[0] if str(e) else type(e).__name__})")


def read_env_args(f: h5py.File, path) -> dict:
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        raise dataset_error(path, "data", "missing group (expected the robomimic 'data' group)")
    raw = data.attrs.get("env_args")
    if raw is None:
        raise dataset_error(path, "data.attrs['env_args']", "missing (expected JSON with env_name, env_type, env_kwargs)")
    try:
        args = json.loads(raw)
    except (TypeError, ValueError) as e:
        raise dataset_error(path, "data.attrs['env_args']", f"not valid JSON ({e})")
    if not isinstance(args, dict) or not isinstance(args.get("env_name"), str):
        raise dataset_error(path, "data.attrs['env_args']", "expected a JSON object with a string 'env_name'")
    return args


def _read(ds: h5py.Dataset, path, where):
    try:
        return ds[()]
    except (OSError, RuntimeError, ValueError) as e:
        raise dataset_error(path, where, f"unreadable ({str(e).splitlines()[0] if str(e) else type(e).__name__}); the file is corrupt or truncated")


def _check_field(grp: h5py.Group, field: schema.Field, n: int, path, where: str, image_hw: dict):
    ds = grp.get(field.name)
    if ds is None:
        raise dataset_error(path, where, "missing")
    if not isinstance(ds, h5py.Dataset):
        raise dataset_error(path, where, "expected a dataset, found a group")
    shape = ds.shape
    want = ("N",) + tuple("*" if s is None else s for s in field.shape)
    if len(shape) != len(want) or any(w != "*" and w != "N" and w != s for w, s in zip(want, shape)):
        raise dataset_error(path, where, f"shape {shape}, expected ({', '.join(map(str, want))})")
    if shape[0] != n:
        raise dataset_error(path, where, f"{shape[0]} frames, but num_samples = {n}")
    kind = ds.dtype.kind
    if field.kind == "depth":
        hw, ref = tuple(shape[1:3]), image_hw.get("hw")
        if ds.dtype.kind != "f":
            raise dataset_error(path, where, f"dtype {ds.dtype}, expected float metres")
        if ref is not None and ref[0] != hw:
            raise dataset_error(path, where, f"depth size {hw}, but {ref[1]} has {ref[0]}: expected the depth "
                                "registered to the agent view, pixel for pixel")
        try:
            ds[n - 1]  # not read whole (an image's size per frame): the last frame readable -> not truncated
        except (OSError, RuntimeError) as e:
            raise dataset_error(path, where, f"last frame unreadable ({str(e).splitlines()[0]}); the file is corrupt or truncated")
        return None
    if field.kind == "image":
        if ds.dtype != np.uint8:
            raise dataset_error(path, where, f"dtype {ds.dtype}, expected uint8")
        hw = tuple(shape[1:3])
        ref = image_hw.setdefault("hw", (hw, where))
        if ref[0] != hw:
            raise dataset_error(path, where, f"image size {hw}, but {ref[1]} has {ref[0]}")
        if n:
            try:
                ds[n - 1]  # last chunk readable -> not truncated
            except (OSError, RuntimeError) as e:
                raise dataset_error(path, where, f"last frame unreadable ({str(e).splitlines()[0]}); the file is corrupt or truncated")
        return None
    if kind not in "fiub":
        raise dataset_error(path, where, f"dtype {ds.dtype}, expected a numeric dtype")
    x = _read(ds, path, where)
    if kind == "f" and not np.isfinite(x).all():
        t = int(np.argwhere(~np.isfinite(x.reshape(n, -1)))[0, 0])
        raise dataset_error(path, where, f"frame {t}: non-finite value (NaN/inf)")
    if field.kind == "extrinsic":
        try:
            check_se3(x, field.name)
        except ValueError:
            for t in range(n):  # name the first bad frame
                try:
                    check_se3(x[t], field.name)
                except ValueError as e:
                    raise dataset_error(path, where, f"frame {t}: {e}")
    if field.kind == "intrinsic":
        bad = (x[:, 0, 0] <= 0) | (x[:, 1, 1] <= 0) | (np.abs(x[:, 2] - [0.0, 0.0, 1.0]).max(-1) > 1e-6)
        if bad.any():
            raise dataset_error(path, where, f"frame {int(np.argmax(bad))}: not a pinhole matrix (fx, fy > 0, last row 0 0 1)")
    if field.name == "actions" and n:
        big = np.abs(x).max(-1) > 1.0 + ACTION_TOL
        if big.any():
            t = int(np.argmax(big))
            raise dataset_error(path, where, f"frame {t}: action {np.round(x[t], 4).tolist()} outside [-1, 1]")
    return x


def validate_file(f: h5py.File, path, require_rendered: bool = True) -> dict:
    """Validate an open file; returns {"env_args", "demos" (numeric order), "num_samples", "image_hw"}.

    ``require_rendered=False`` accepts files without images/camera poses (robomimic low_dim files,
    the input of :func:`synih.data.rerender.rerender`).
    """
    env_args = read_env_args(f, path)
    data = f["data"]
    demos = schema.sorted_demo_names(data.keys())
    if not demos:
        raise dataset_error(path, "data", "no demo_N groups")
    seen = {}
    for name in demos:  # demo_1 and demo_01 would become one episode of the buffer
        other = seen.setdefault(schema.demo_index(name), name)
        if other != name:
            raise dataset_error(path, f"data/{name}", f"same demo number as data/{other}; expected unique demo_N names")
    fields = schema.ALL_FIELDS if require_rendered else tuple(x for x in schema.ALL_FIELDS if x not in schema.RENDERED_FIELDS)
    image_hw, num_samples, dims = {}, {}, {}
    # Real-robot recordings (synih.data.import_bag / import_lerobot) have no simulator scene to replay.
    simulated = env_args.get("env_kwargs", {}).get("source") not in ("rosbag", "lerobot")
    for name in demos:
        grp = data[name]
        n = grp.attrs.get("num_samples")
        if n is None or not np.issubdtype(np.asarray(n).dtype, np.integer) or int(n) < 1:
            raise dataset_error(path, f"{name}.attrs['num_samples']", f"{n!r}, expected a positive integer")
        n = int(n)
        mf = grp.attrs.get("model_file")
        if simulated and (not isinstance(mf, str) or "<mujoco" not in mf):
            raise dataset_error(path, f"{name}.attrs['model_file']", "missing or not an MJCF xml string")
        for field in fields + ((schema.DEPTH_FIELD,) if schema.DEPTH_FIELD.name in grp else ()):
            where = f"{name}/{field.name}"
            _check_field(grp, field, n, path, where, image_hw)
            if field.name in ("actions", "states"):
                d = grp[field.name].shape[1]
                ref = dims.setdefault(field.name, (d, name))
                if ref[0] != d:
                    raise dataset_error(path, where, f"width {d}, but {ref[1]} has {ref[0]}")
        num_samples[name] = n
    total = data.attrs.get("total")
    if total is not None and int(total) != sum(num_samples.values()):
        raise dataset_error(path, "data.attrs['total']", f"{int(total)}, but the demos hold {sum(num_samples.values())} frames")
    masks = f.get("mask")
    if masks is not None:
        for m in masks.keys():
            names = [s.decode() if isinstance(s, bytes) else str(s) for s in _read(masks[m], path, f"mask/{m}")]
            missing = sorted(set(names) - set(demos))
            if missing:
                raise dataset_error(path, f"mask/{m}", f"names demos that do not exist: {missing[:3]}")
        split = {}
        for m in (m for m in schema.MASKS if m in masks):
            for s_ in _read(masks[m], path, f"mask/{m}"):
                name = s_.decode() if isinstance(s_, bytes) else str(s_)
                if split.setdefault(name, m) != m:
                    raise dataset_error(path, f"mask/{m}", f"{name} is also in mask/{split[name]}; the train and"
                                        " valid splits must be disjoint (validation frames would leak into training)")
    return {"env_args": env_args, "demos": demos, "num_samples": num_samples, "image_hw": image_hw.get("hw", (None,))[0]}


def validate_dataset(path, require_rendered: bool = True) -> dict:
    """Open, validate and close ``path``; raises :class:`DatasetError` at the first problem."""
    with open_h5(path) as f:
        try:
            return validate_file(f, path, require_rendered)
        except (OSError, KeyError, RuntimeError) as e:  # anything h5py throws on a damaged file
            raise dataset_error(path, "", f"unreadable ({str(e).splitlines()[0] if str(e) else type(e).__name__}); the file is corrupt or truncated")
