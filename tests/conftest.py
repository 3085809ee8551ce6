"""Test-wide settings (headless EGL rendering by default, one torch thread: 2 shared cores), the
tiny models several test modules build (``from conftest import ...``) and the smoke pipeline's
run that the end-to-end tests start from (``smoke_run``)."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports robosuite/mujoco

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than ~20 s (deselect with -m 'not slow')")


# The policy cameras of each view config in conf/views/ (tests build policies without Hydra).
VIEW_CAMERAS = {"av": ("agentview",), "av_gtih": ("agentview", "robot0_eye_in_hand"),
                "av_synih": ("agentview", "robot0_eye_in_hand")}

# The tiny pixel-space synthesizer of the tests (NVSConfig fields): the real code paths, built in
# well under a second. Files change single fields, e.g. {**TINY_NVS, "num_inference_steps": 2}.
TINY_NVS = dict(name="test", image_size=16, latent="pixel", unet_channels=(32, 64), unet_attention=(False, True),
                unet_heads=2, clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2,
                clip_mlp_dim=64, embed_dim=32, prediction_type="sample", zero_terminal_snr=True, num_inference_steps=1)


def tiny_policy(views: str = "av_gtih"):
    """A dual- or single-view FMP policy at 32 px (obs_horizon 2, 4 actions per query), its
    normalizers fitted to Lift-sized ranges, in eval mode; the same weights every call."""
    from tensordict import TensorDict

    from synih import keys
    from synih.modules.policy import PROPRIO_DIMS, PolicyConfig, VisuomotorPolicy

    cfg = PolicyConfig(
        cameras=VIEW_CAMERAS[views], image_size=(32, 32), action_dim=7, obs_horizon=2, pred_horizon=8,
        n_action_steps=4, width=8, stem_pool=False, feature_dim=16, num_keypoints=8, down_dims=(16, 32),
        time_embed_dim=16, num_inference_steps=2,
    )  # fmt: skip
    torch.manual_seed(0)
    # normalizer ranges of the right order of magnitude for Lift (two rows: min, max)
    ranges = {keys.ACTION: (-1.0, 1.0), keys.EEF_POS: (-0.3, 1.2), keys.EEF_QUAT: (-1.0, 1.0), keys.GRIPPER_QPOS: (-0.05, 0.05)}
    dims = {keys.ACTION: 7, **PROPRIO_DIMS}
    data = TensorDict({k: torch.tensor([[lo] * dims[k], [hi] * dims[k]]) for k, (lo, hi) in ranges.items()}, batch_size=[2])
    return VisuomotorPolicy(cfg).fit_normalizers(data).eval()


def tiny_synthesis():
    """The in-hand synthesis transform of a tiny diffusion synthesizer (1 DDIM step, seeded noise);
    module level, so evaluation can take it as its transform factory."""
    from zeronvs_fixture import tiny_config

    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
    from synih.transforms import SynthesizeInHand

    torch.manual_seed(0)
    cfg = NVSConfig(**{**tiny_config().to_dict(), "latent": "pixel", "image_size": 16, "unet_channels": (32, 64),
                       "unet_attention": (False, True)})
    return SynthesizeInHand(NVSModule(NVSModel(cfg), num_steps=1, seed=0))


def train_cli(*overrides, cwd=ROOT, stderr=False, timeout=1500):
    """``python train.py profile=smoke logger=none threads=1 *overrides`` in a subprocess, asserted to
    exit 0; its stdout, or (stdout, stderr) with ``stderr``."""
    out = subprocess.run([sys.executable, "train.py", "profile=smoke", "logger=none", "threads=1", *overrides],
                         cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return (out.stdout, out.stderr) if stderr else out.stdout


@dataclasses.dataclass(frozen=True)
class SmokeRun:
    """One ``python train.py profile=smoke`` run (Lift, ``views=av_synih``): its data root (the
    demonstrations, their reprojection, the synthesizer, both policies, the AV-only evaluation),
    its run directory and what it printed."""

    data: Path
    run: Path
    stdout: str
    stderr: str

    @property
    def results(self) -> dict:
        return json.loads((self.run / "results.json").read_text())

    def copy_data(self, dst: Path, without: tuple[str, ...] = ()) -> str:
        """Copy the data root to ``dst``, less the artifact kinds in ``without`` (e.g. ``("policy",
        "eval")`` to have the policies trained again); its models stay valid there, since their keys
        hold the demonstrations' content, not their path. Returns the ``data.root=`` override."""
        shutil.copytree(self.data, dst, ignore=shutil.ignore_patterns("*.lock"))
        for kind in without:
            shutil.rmtree(dst / "artifacts" / kind)
        return f"data.root={dst}"


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> SmokeRun:
    """The smoke pipeline run once for the session, so the end-to-end tests start from its models
    instead of collecting and training the same ones again; built under a lock in the session's
    temporary root, which pytest-xdist's workers share."""
    from synih.artifacts import file_lock

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root = shared / "smoke_run"
    with file_lock(shared / "smoke_run.lock", "the session's smoke run"):
        if not (root / "stderr.txt").exists():
            out, err = train_cli(f"data.root={root / 'data'}", f"hydra.run.dir={root / 'run'}", stderr=True)
            (root / "stdout.txt").write_text(out)
            (root / "stderr.txt").write_text(err)  # written last: the run is complete
    return SmokeRun(data=root / "data", run=root / "run", stdout=(root / "stdout.txt").read_text(),
                    stderr=(root / "stderr.txt").read_text())
