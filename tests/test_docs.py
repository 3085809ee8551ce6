"""The commands and code of README.md and docs/*.md run as printed: every ``python train.py`` line
composes with Hydra and passes the config checks, every ``python -m synih...`` line's module
answers ``--help`` with each flag the line uses, and the README's Python API example runs on the
models a ``profile=smoke`` run builds (the default kind: the agent view reprojected by its depth)."""

import contextlib
import io
import itertools
import re
import runpy
import shlex
import shutil
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def fenced(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)


def shell_commands(text: str) -> list[list[str]]:
    """The commands of a page's ```bash blocks as argument lists: ``\\`` continuations joined,
    comments dropped, ``&&`` chains split."""
    out = []
    for block in fenced(text, "bash"):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            for is_sep, group in itertools.groupby(words, lambda w: w == "&&"):
                if not is_sep:
                    out.append(list(group))
    return out


COMMANDS = [(page.name, words) for page in PAGES for words in shell_commands(page.read_text())]


def _after(words: list[str], pick) -> list[str] | None:
    """The arguments after the first word ``pick`` accepts, if a python interpreter runs it."""
    for i, w in enumerate(words):
        if pick(w, words[i - 1] if i else "") and any(Path(v).name.startswith("python") for v in words[:i]):
            return words[i + 1:]
    return None


TRAIN = [(page, args) for page, words in COMMANDS
         if (args := _after(words, lambda w, prev: Path(w).name == "train.py")) is not None]
MODULES = [(page, words[words.index("-m") + 1], args) for page, words in COMMANDS
           if (args := _after(words, lambda w, prev: prev == "-m" and w.startswith("synih"))) is not None]


def test_the_readme_opens_with_the_install_and_test_commands():
    blocks = fenced((ROOT / "README.md").read_text(), "bash")
    assert blocks[0] == "bash scripts/install.sh && MUJOCO_GL=egl .venv/bin/python train.py\n"
    assert blocks[1] == ".venv/bin/python -m pytest tests\n"


def test_the_pages_hold_the_commands_checked_here():
    assert len(TRAIN) >= 20 and {m for _, m, _ in MODULES} >= {"synih.report", "synih.ablate", "synih.deploy",
                                                               "synih.data.import_bag", "synih.data.import_lerobot",
                                                               "synih.data.export_lerobot"}
    for page, words in COMMANDS:  # scripts a command runs exist
        for w in words:
            if w.endswith((".py", ".sh")) and "/" in w and not w.startswith("/"):
                assert (ROOT / w).is_file(), f"{page}: {' '.join(words)}: no {w}"


def _split_sweep(value: str) -> list[str]:
    """``a,b,[c,d]`` -> ``["a", "b", "[c,d]"]``: Hydra's sweep, commas inside brackets kept."""
    parts, depth, cur = [], 0, ""
    for ch in value:
        depth += (ch in "[{(") - (ch in "]})")
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return [*parts, cur]


def train_jobs(args: list[str]) -> list[list[str]]:
    """The override lists of the jobs ``python train.py ARGS`` runs: one, or for ``--multirun``
    enough jobs that every swept value is composed once."""
    flags = {"--multirun", "-m"}
    args = [a for i, a in enumerate(args) if a != "--cfg" and (i == 0 or args[i - 1] != "--cfg")]
    unknown = [a for a in args if a.startswith("-") and a not in flags]
    assert not unknown, f"train.py flags not checked here: {unknown}"
    overrides = [a for a in args if a not in flags]
    if not flags & set(args):
        return [overrides]
    choices = [[f"{o.split('=', 1)[0]}={v}" for v in _split_sweep(o.split("=", 1)[1])] if "=" in o else [o]
               for o in overrides]
    return [[c[i % len(c)] for c in choices] for i in range(max(len(c) for c in choices))]


def compose_job(overrides: list[str], conf: Path = ROOT / "conf"):
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose(config_name="config", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize("page, args", TRAIN, ids=[f"{p}:{' '.join(a)[:60]}" for p, a in TRAIN])
def test_train_commands_compose_and_pass_the_config_checks(page, args, tmp_path):
    from synih.data.validate import DatasetError
    from synih.stages.checks import check_config
    from synih.stages.prior import pretrain_tasks, stage_nvs_prior
    from synih.stages.settings import settings_from

    for overrides in train_jobs(args):
        if not any(o.startswith("data.root=") for o in overrides):
            overrides = [*overrides, f"data.root={tmp_path}"]
        cfg = compose_job(overrides)
        for task in pretrain_tasks(settings_from(cfg).synth):  # a prior's tasks are collected beforehand (the page's first command)
            (Path(cfg.data.root) / task).mkdir(parents=True, exist_ok=True)
            (Path(cfg.data.root) / task / "demos.hdf5").touch()
        synth = check_config(cfg).synth
        if pretrain_tasks(synth):  # the prior's own refusals come first; these placeholders stop it at the reading
            with pytest.raises(DatasetError):
                stage_nvs_prior(synth)


def module_help(module: str, args: list[str]) -> str:
    """What ``python -m MODULE ARGS --help`` prints (in this process: import + argparse), where ARGS
    are the command's words before its first flag (a subcommand, positionals); asserts exit 0."""
    argv = [module, *itertools.takewhile(lambda a: not a.startswith("-"), args), "--help"]
    out, old = io.StringIO(), sys.argv
    try:
        sys.argv = argv
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as stop:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        sys.argv = old
    assert stop.value.code in (0, None), f"{' '.join(argv)}: exit {stop.value.code}"
    return out.getvalue()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # runpy: the module is imported already
@pytest.mark.parametrize("page, module, args", MODULES, ids=[f"{p}:{m} {' '.join(a)[:50]}" for p, m, a in MODULES])
def test_module_commands_answer_help_with_every_flag_they_use(page, module, args):
    text = module_help(module, args)
    assert "usage:" in text
    for flag in {a.split("=", 1)[0] for a in args if a.startswith("--")}:
        assert re.search(rf"{re.escape(flag)}\b", text), f"{page}: python -m {module}: {flag} is not in its --help"


def test_the_task_config_for_ones_own_robot_composes_and_passes_the_config_checks(tmp_path):
    from synih.stages.checks import check_config

    yaml = [b for b in fenced((ROOT / "docs" / "real_robot.md").read_text(), "yaml")
            if b.split("\n")[1].startswith("# conf/task/")]
    assert len(yaml) == 1
    name = yaml[0].split("\n")[1].split()[1]  # '# conf/task/NAME.yaml ...'
    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "conf", conf)
    (conf / name.removeprefix("conf/")).write_text(yaml[0])
    task = Path(name).stem
    for stage in ("nvs", "policy"):
        cfg = compose_job([f"task={task}", f"stage={stage}", "nvs.model.av_source_size=0"], conf)
        settings = check_config(cfg)
    assert cfg.task.name == task and cfg.task.env_name is None and cfg.policy.obs_horizon == 1
    assert settings.demos.image_hw == (240, 320)


def readme_api_example() -> str:
    text = (ROOT / "README.md").read_text()
    return fenced(text[text.index("## Python API"):], "python")[0]


def test_readme_python_api_example_runs_as_printed_on_the_models_train_py_builds(smoke_run, tmp_path, monkeypatch,
                                                                                  capsys):
    from synih import keys
    from synih.artifacts import find

    smoke_run.copy_data(tmp_path / "data")
    arts = tmp_path / "data" / "artifacts"
    unfinished = arts / "nvs" / "unfinished"
    unfinished.mkdir()
    (unfinished / "spec.json").write_text('{"task": "lift"}')  # no DONE: never picked
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    scope: dict = {}
    exec(compile(readme_api_example(), "README.md", "exec"), scope)
    assert re.search(r"success: (True|False)", capsys.readouterr().out)
    synthesizer, policy, rollout = scope["synthesizer"], scope["policy"], scope["rollout"]
    assert synthesizer.config.av_warp  # the default kind: it reads the reprojected agent view ...
    assert keys.AV_WARP in rollout.keys(True, True)  # ... which the example's env stack drew
    wrist = scope["wrist"]
    assert wrist.dtype == torch.uint8 and tuple(wrist.shape) == (3, *policy.config.image_size)
    assert unfinished not in find(arts, "nvs", task="lift")


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_relative_link_and_image_of_a_page_exists(page):
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)  # code is checked above
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        linked = (page.parent / path).resolve() if path else page
        assert linked.exists(), f"{page.name}: link to {target}: no such file"
        if anchor and linked.suffix == ".md":
            headings = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                        for h in re.findall(r"^#+ (.*)$", linked.read_text(), re.M)}
            assert anchor in headings, f"{page.name}: link to {target}: no heading #{anchor}"
