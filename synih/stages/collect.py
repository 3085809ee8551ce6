"""The collection stage: the task's demonstrations, collected (or extended) when missing, and the
replay buffer over them.
"""

from __future__ import annotations

from pathlib import Path

from synih.stages.settings import DemoSettings


def stage_collect(s: DemoSettings, locked: bool = False) -> Path:
    """Write (or extend to) ``collect.num_demos`` successful expert demonstrations, holding the
    file's lock (``locked``: the caller holds it)."""
    from synih.artifacts import file_lock

    path = s.path
    if not s.task.simulated:  # a real-robot task (conf/task/strawberry.yaml): nothing to simulate
        raise ValueError(f"task={s.task.name} is recorded on a real robot, stage=collect cannot simulate it: import its "
                         f"demonstrations with `python -m synih.data.import_bag BAG [BAG ...] --calib calib.yaml --out {path}`")
    if not locked:
        with file_lock(path.with_name(path.name + ".lock"), f"the collection of {path}"):
            return stage_collect(s, locked=True)
    from synih.data.collect import collect_demos

    summary = collect_demos(
        s.task.env_name, path, s.num_demos, image_size=int(s.env.image_size), workers=s.workers, seed=s.seed,
        horizon=int(s.task.horizon), val_ratio=s.val_ratio, cheap_render=s.env.cheap_render,
        commit_every_s=s.commit_every_s,
    )
    print(f"[collect] {summary.total_demos} demos of {s.task.name} in {path} "
          f"({summary.demos} new, {summary.failures} failed attempts, {summary.seconds_per_demo:.1f} s/demo)")
    return path


def ensure_demos(s: DemoSettings) -> Path:
    """The task's demonstrations, collected first if missing, extended if the file holds fewer
    than ``collect.num_demos`` (a file with more is refused: the models would not be the ones the
    config names). Jobs sharing ``data.root`` take turns: one collects while the others wait."""
    from synih.artifacts import file_lock

    path = s.path
    if not path.exists():
        with file_lock(path.with_name(path.name + ".lock"), f"the collection of {path}"):
            if not path.exists():
                return stage_collect(s, locked=True)
    check_demos_task(s, path)
    if not s.task.simulated:  # a real-robot recording holds what was recorded
        return path
    have, want = demo_count(path), s.num_demos
    if have > want:
        raise ValueError(f"{path}: holds {have} demonstrations but collect.num_demos={want} (task.cpu.num_demos at "
                         f"profile=cpu); set it to {have} or point data.root elsewhere")
    if have < want:
        print(f"[collect] {path} holds {have} of collect.num_demos={want} demonstrations: collecting the rest")
        stage_collect(s)
    return path


def demo_count(path: Path) -> int:
    """The number of demonstrations (``data/demo_N`` groups) in a dataset file."""
    from synih.data import schema
    from synih.data.validate import open_h5

    with open_h5(path) as f:
        return len(schema.sorted_demo_names(f["data"].keys()))


def check_demos_task(s: DemoSettings, path: Path) -> None:
    """Refuse a demonstration file of another env than the task's (e.g. Lift demos under
    ``data.root/can``): a policy trained on it would be evaluated on the wrong task; or rendered
    at another size than ``env.image_size``: the policy would train on images the evaluation's
    env does not render."""
    from synih.data import schema
    from synih.data.validate import open_h5, read_env_args

    want = s.task.env_name
    if want is None:  # a real-robot task: its file names the recording, not a simulator env
        return
    with open_h5(path) as f:  # the attributes and one shape: loading the buffer validates the rest
        have = read_env_args(f, path)["env_name"]
        demos = schema.sorted_demo_names(f["data"].keys())
        image = f["data"][demos[0]].get(schema.IMAGE_FIELDS[0].name) if demos else None
        hw = s.image_hw if image is None else tuple(image.shape[1:3])
    if have != want:
        raise ValueError(f"{path}: holds {have} demonstrations (data.attrs['env_args'].env_name), but task="
                         f"{s.task.name} runs {want}; move the file away or point data.root elsewhere")
    if hw != s.image_hw:
        raise ValueError(f"{path}: holds {hw[0]}x{hw[1]} px demonstrations, but env.image_size={s.env.image_size} "
                         f"(task.cpu.image_size at profile=cpu); re-render them with synih.data.rerender.rerender, "
                         f"or point data.root elsewhere")


def demos_buffer(s: DemoSettings):
    """The replay buffer over the task's demonstrations (:func:`ensure_demos`) and their fingerprint."""
    from synih.data.buffer import fingerprint, load_buffer

    path = ensure_demos(s)
    return load_buffer(path), fingerprint(path)
