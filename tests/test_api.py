"""The README's Python API example runs as printed, on models saved in the artifact layout that
``python train.py`` writes (tiny ones built here instead of trained)."""

import json
import re
from pathlib import Path

import torch

from synih import keys
from synih.artifacts import find

ROOT = Path(__file__).resolve().parents[1]


def readme_api_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### From Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _artifact(root: Path, kind: str, name: str, spec: dict) -> Path:
    d = root / kind / name
    d.mkdir(parents=True)
    (d / "spec.json").write_text(json.dumps(spec))
    return d


def test_readme_python_api_example_runs_as_printed(tmp_path, monkeypatch, capsys):
    import dataclasses

    from conftest import tiny_policy, tiny_synthesis

    from synih.modules.checkpoint import save_checkpoint
    from synih.modules.nvs import save_nvs

    arts = tmp_path / "data" / "artifacts"
    dual = tiny_policy("av_gtih")
    config = dataclasses.replace(dual.config, image_size=(64, 64))
    policy = type(dual)(config)
    policy.load_state_dict(dual.state_dict())
    d = _artifact(arts, "policy", "dual", {"task": "lift", "cameras": list(keys.CAMERAS)})
    save_checkpoint(d / "policy", policy, config.to_dict())
    (d / "DONE").touch()
    d = _artifact(arts, "nvs", "small", {"task": "lift"})
    save_nvs(d / "nvs", tiny_synthesis().module.model)
    (d / "DONE").touch()
    _artifact(arts, "nvs", "unfinished", {"task": "lift"})  # no DONE: never picked

    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    scope: dict = {}
    exec(compile(readme_api_example(), "README.md", "exec"), scope)
    out = capsys.readouterr().out
    assert re.search(r"success: (True|False)", out)
    wrist = scope["wrist"]
    assert wrist.dtype == torch.uint8 and tuple(wrist.shape) == (3, 64, 64)
    assert find(arts, "nvs", task="lift") == [arts / "nvs" / "small"]
