"""The ablation sweeps, one command each: jobs of ``train.py``, then a table and a plot.

    python -m synih.ablate NAME [hydra overrides] [--out DIR] [--dry-run] [--force] [--only A,B] [--base PATH]

Run from the synih checkout: ``NAME`` is a sweep definition in ``conf/ablation/NAME.yaml`` of the
current directory (calibration, depth_noise, nvs_objective, nvs_inputs, nvs_pose_map, nvs_hidden_gripper, nvs_gripper_crop, nvs_resolution, nvs_steps, nvs_source_size, nvs_onpolicy, nvs_warp,
crop, backbone, pretrained_vs_finetuned)::

    title: what the sweep asks
    views: [av, av_gtih, av_synih]    # every variant runs under each of these view configs
    variants: {NAME: [overrides]}     # what differs between the arms
    common: [overrides]               # optional: what every variant (and the base) starts with, e.g. the
                                      #   synthesizer the sweep was measured with where it is not the default
    base: [overrides]                 # optional: a synthesizer trained first (train.py stage=nvs);
                                      #   its model directory replaces <base> in the variants
    plot: bars | line                 # line: success vs eval.pose_noise (calibration)
    grid: [variant, ...]              # optional: image grid AV | GT-IH | these variants' synthesizers

Job ``<variant>-<views>`` runs ``python train.py threads=1 <variant overrides> views=V <your
overrides> hydra.run.dir=OUT/NAME/<job>``, one after the other; your overrides apply to every job
and may not set what the sweep varies (views, or a key two variants set differently). train.py
caches every model by the config that made it, so the jobs of a sweep (and of the main run) share
what they have in common. A job whose ``results.json`` exists and whose recorded overrides
(Hydra's ``.hydra/overrides.yaml``) match is skipped, so a killed sweep resumes; a job whose
config equals a finished job of another sweep under ``OUT`` (e.g. the default arm they share)
copies its ``results.json`` (``reused_from`` says whose); ``--force`` reruns. The table lists
every variant done so far (runs of ``--only`` subsets add up) and the overrides a job ran with
beyond its variant's. Finally ``OUT/NAME/results.md``, ``results.csv``, ``results.png`` (grouped
bars of success per view config, or for ``plot: line`` success vs rotation and vs translation
error; NVS PSNR / SSIM are the held-out offline metrics, on exact poses), ``nvs_metrics.png``
where the variants' synthesizers differ, and ``nvs_grid.png`` if the sweep has a ``grid``.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from synih.files import atomic_path, write_text


def project_dir() -> Path:
    """The checkout the sweeps run in: the current directory, holding ``train.py`` and ``conf/``
    (the sweeps are jobs of that train.py, with its configs)."""
    here = Path.cwd()
    if not (here / "train.py").is_file() or not (here / "conf" / "config.yaml").is_file():
        raise FileNotFoundError(f"{here}: no train.py and conf/config.yaml here; run python -m synih.ablate from the synih checkout")
    return here


def ablation_dir() -> Path:
    """``conf/ablation/`` of the project: one YAML per sweep."""
    return project_dir() / "conf" / "ablation"
BASE_TOKEN = "<base>"
PLOTS = ("bars", "line")


def override_key(override: str) -> str:
    """The config key a Hydra override sets: ``++nvs.base=X`` -> ``nvs.base``."""
    return override.split("=", 1)[0].lstrip("+~")


@dataclass(frozen=True)
class Job:
    """One run of train.py: ``overrides`` are its config overrides, in order (the last one wins)."""

    name: str
    variant: str
    views: str
    overrides: tuple[str, ...]

    def command(self, run_dir: Path) -> list[str]:
        return [sys.executable, str(project_dir() / "train.py"), *self.overrides, f"hydra.run.dir={run_dir}"]


@dataclass(frozen=True)
class Ablation:
    """A sweep definition (see the module docstring); built by :func:`load_ablation`."""

    name: str
    title: str
    views: tuple[str, ...]
    variants: dict[str, tuple[str, ...]]
    base: tuple[str, ...] | None = None
    plot: str = "bars"
    grid: tuple[str, ...] = ()

    def __post_init__(self):
        where = f"ablation {self.name}"
        if not self.views or not all(isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9_]+", v) for v in self.views):
            raise ValueError(f"{where}: views={list(self.views)}, expected a non-empty list of view config names")
        if not self.variants:
            raise ValueError(f"{where}: no variants")
        for name, overrides in self.variants.items():
            if not re.fullmatch(r"[A-Za-z0-9_.]+", name):
                raise ValueError(f"{where}: variant name {name!r}: expected letters, digits, '_' or '.'")
            if any(not isinstance(o, str) or "=" not in o for o in overrides):
                raise ValueError(f"{where}: variant {name}: expected a list of key=value overrides, got {list(overrides)}")
            if any(override_key(o) == "views" for o in overrides):
                raise ValueError(f"{where}: variant {name} sets views; list the view configs under `views:`")
        if self.plot not in PLOTS:
            raise ValueError(f"{where}: plot={self.plot!r}, expected one of {PLOTS}")
        unknown = sorted(set(self.grid) - set(self.variants))
        if unknown:
            raise ValueError(f"{where}: grid names {unknown}, which are not variants ({sorted(self.variants)})")
        if self.grid and not synthesized_views(self.views):
            raise ValueError(f"{where}: a grid of synthesized views needs a view config whose in_hand_source is nvs "
                             f"among views={list(self.views)}")
        uses_base = any(BASE_TOKEN in o for ov in self.variants.values() for o in ov)
        if uses_base and self.base is None:
            raise ValueError(f"{where}: variants use {BASE_TOKEN} but there is no `base:` to train it")

    @property
    def varied_keys(self) -> set[str]:
        """``views`` and every key that two variants set to different values."""
        values: dict[str, set[str]] = {}
        for overrides in self.variants.values():
            for o in overrides:
                values.setdefault(override_key(o), set()).add(o.split("=", 1)[1])
        return {"views"} | {k for k, v in values.items() if len(v) > 1}

    def uses_base(self, variants) -> bool:
        return any(BASE_TOKEN in o for v in variants for o in self.variants[v])

    def selected(self, only: list[str] | None) -> list[str]:
        if not only:
            return list(self.variants)
        unknown = sorted(set(only) - set(self.variants))
        if unknown:
            raise ValueError(f"ablation {self.name}: --only {unknown}: not variants (have {sorted(self.variants)})")
        return [v for v in self.variants if v in only]

    def check_overrides(self, overrides) -> None:
        clash = sorted({override_key(o) for o in overrides} & self.varied_keys)
        if clash:
            raise ValueError(f"ablation {self.name}: your overrides set {clash}, which this sweep varies")

    def jobs(self, overrides=(), base_dir: str | None = None, only: list[str] | None = None) -> list[Job]:
        """Every (variant, views) job: ``threads=1``, the variant's overrides, ``views=V``, then
        ``overrides`` (last, so they win). ``<base>`` stays literal while ``base_dir`` is None."""
        overrides = list(overrides)
        self.check_overrides(overrides)
        out = []
        for variant in self.selected(only):
            mine = [o.replace(BASE_TOKEN, base_dir) if base_dir is not None else o for o in self.variants[variant]]
            for views in self.views:
                job_overrides = ("threads=1", *mine, f"views={views}", *overrides)
                out.append(Job(f"{variant}-{views}", variant, views, job_overrides))
        return out

    def base_overrides(self, overrides=()) -> tuple[str, ...]:
        """Overrides of the base synthesizer's job: ``threads=1``, ``overrides``, ``base``, ``stage=nvs``."""
        return ("threads=1", *overrides, *(self.base or ()), "stage=nvs")


def available() -> list[str]:
    """The sweep names of ``conf/ablation/`` (none outside a checkout)."""
    try:
        return sorted(p.stem for p in ablation_dir().glob("*.yaml"))
    except FileNotFoundError:
        return []


def load_ablation(name: str, directory: Path | None = None) -> Ablation:
    """The sweep ``directory/name.yaml`` (default ``conf/ablation/``; one-line errors for a missing
    file or a bad entry)."""
    from omegaconf import OmegaConf

    path = Path(directory if directory is not None else ablation_dir()) / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"ablation {name!r}: no {path} (available: {', '.join(available())})")
    raw = OmegaConf.to_container(OmegaConf.load(path))
    allowed = {"title", "views", "variants", "common", "base", "plot", "grid"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; valid keys: {sorted(allowed)}")
    variants = raw.get("variants") or {}
    if not isinstance(variants, dict):
        raise ValueError(f"{path}: variants must map a name to a list of overrides")
    common = raw.get("common") or []
    if not isinstance(common, list):
        raise ValueError(f"{path}: common must be a list of overrides, got {common!r}")
    return Ablation(
        name=name, title=str(raw.get("title", name)), views=tuple(raw.get("views") or ()),
        variants={str(k): tuple(common) + tuple(v or ()) for k, v in variants.items()},
        base=None if raw.get("base") is None else tuple(common) + tuple(raw["base"]), plot=str(raw.get("plot", "bars")),
        grid=tuple(raw.get("grid") or ()),
    )  # fmt: skip


def synthesized_views(views) -> list[str]:
    """Those of the view configs ``views`` whose in-hand image the synthesizer writes."""
    return [v for v in views if compose_config([f"views={v}"]).views.in_hand_source == "nvs"]


def compose_config(overrides):
    """The config train.py would run with ``overrides`` (Hydra compose, nothing runs)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(project_dir() / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


# ------------------------------------------------------------------------------------ running
def _train(cmd: list[str], what: str) -> None:
    print(f"[ablate] {what}: {shlex.join(cmd)}", flush=True)
    rc = subprocess.run(cmd).returncode  # the job chooses its GL backend as it imports synih.envs
    if rc != 0:
        raise RuntimeError(f"[ablate] {what} failed (exit {rc}): {shlex.join(cmd)}")


def is_done(job: Job, run_dir: Path) -> bool:
    """``results.json`` exists and Hydra recorded exactly this job's overrides."""
    from omegaconf import OmegaConf

    recorded = run_dir / ".hydra" / "overrides.yaml"
    if not (run_dir / "results.json").is_file() or not recorded.is_file():
        return False
    return list(OmegaConf.load(recorded)) == list(job.overrides)


def _saved_config(run_dir: Path):
    from omegaconf import OmegaConf

    saved = run_dir / ".hydra" / "config.yaml"
    return OmegaConf.to_container(OmegaConf.load(saved), resolve=False) if saved.is_file() else None


def finished_twin(job: Job, run_dir: Path, out_root: Path) -> Path | None:
    """A finished job directory under ``out_root/<sweep>/<job>/`` (any sweep) whose saved config
    equals the one ``job`` would run with, or None: e.g. the default arm shared by two sweeps."""
    from omegaconf import OmegaConf

    want = OmegaConf.to_container(compose_config(job.overrides), resolve=False)
    for results in sorted(Path(out_root).glob("*/*/results.json")):
        other = results.parent
        if other.resolve() != Path(run_dir).resolve() and _saved_config(other) == want:
            return other
    return None


def reuse_twin(job: Job, run_dir: Path, twin: Path) -> None:
    """Copy ``twin``'s results.json and saved config into ``run_dir``, recording ``job``'s own
    overrides (so the job counts as done) and where the results came from (``reused_from``)."""
    import shutil

    from omegaconf import OmegaConf

    hydra_dir = run_dir / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(twin / ".hydra" / "config.yaml", hydra_dir / "config.yaml")
    OmegaConf.save(OmegaConf.create(list(job.overrides)), hydra_dir / "overrides.yaml")
    (run_dir / "reused_from").write_text(f"{twin.resolve()}\n")
    with atomic_path(run_dir / "results.json") as tmp:  # last: the job counts as done once everything is there
        shutil.copyfile(twin / "results.json", tmp)


def run_job(job: Job, run_dir: Path, force: bool = False, out_root: Path | None = None) -> Path:
    """Run ``job`` into ``run_dir`` unless it is done; returns its results.json. Unless ``force``,
    a finished job with the same config under ``out_root`` (another sweep's) is reused instead."""
    if not force and is_done(job, run_dir):
        print(f"[ablate] {job.name}: done, reusing {run_dir / 'results.json'}")
    elif not force and out_root is not None and (twin := finished_twin(job, run_dir, out_root)) is not None:
        reuse_twin(job, run_dir, twin)
        print(f"[ablate] {job.name}: same config as {twin}, reusing its results.json")
    else:
        _train(job.command(run_dir), job.name)
    path = run_dir / "results.json"
    if not path.is_file():
        raise RuntimeError(f"[ablate] {job.name}: train.py wrote no {path} (did an override change stage=?)")
    return path


def base_synthesizer(ablation: Ablation, overrides=()) -> str:
    """Train (or reuse) the sweep's base synthesizer; returns its model directory."""
    import torch

    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import stage_nvs

    cmd = [sys.executable, str(project_dir() / "train.py"), *ablation.base_overrides(overrides)]
    _train(cmd, "base synthesizer")
    torch.set_num_threads(1)
    return str(stage_nvs(settings_from(compose_config(ablation.base_overrides(overrides))).synth))  # the cached model just trained


# ------------------------------------------------------------------------------------ report
def read_results(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def result_rows(jobs: list[Job], root: Path) -> list[dict]:
    """One flat row per job with a ``root/<job>/results.json`` (jobs not run yet are left out);
    ``overrides`` are those the job ran with (Hydra's record), less ``threads=1`` and ``views``."""
    from omegaconf import OmegaConf

    rows = []
    for job in jobs:
        path = Path(root) / job.name / "results.json"
        if not path.is_file():
            continue
        r = read_results(path)
        recorded = Path(root) / job.name / ".hydra" / "overrides.yaml"
        overrides = [str(o) for o in OmegaConf.load(recorded)] if recorded.is_file() else list(job.overrides)
        two = r.get("protocols", {}).get("two_stage") or {}
        nvs = r.get("nvs") or {}
        noise = r.get("pose_noise") or {}
        rows.append({
            "job": job.name, "variant": job.variant, "views": r["views"], "label": r.get("label") or r["views"],
            "source": r.get("in_hand_source"),
            "success_mean": r["success_rate_mean"], "success_std": r["success_rate_std"],
            "two_stage_mean": two.get("success_rate_mean"), "two_stage_std": two.get("success_rate_std"),
            "psnr": nvs.get("psnr"), "ssim": nvs.get("ssim"), "ms_per_frame": nvs.get("ms_per_frame"),
            "psnr_mask": nvs.get("psnr_mask"), "psnr_hidden": (nvs.get("gripper_hidden") or {}).get("psnr"),
            "mean_ih_psnr": (nvs.get("baselines") or {}).get("mean_train_ih", {}).get("psnr"),
            "mean_ih_psnr_mask": (nvs.get("baselines") or {}).get("mean_train_ih", {}).get("psnr_mask"),
            "rot_deg": noise.get("rot_deg"), "trans_mm": noise.get("trans_mm"),
            "seeds": len(r["seeds"]), "repeats": r.get("repeats"),
            "overrides": [o for o in overrides if o != "threads=1" and not o.startswith("views=")],
        })  # fmt: skip
    return rows


def extra_overrides(ablation: Ablation, row: dict) -> list[str]:
    """The overrides a row's job ran with beyond its variant's (e.g. ``eval.num_seeds=10``)."""
    own = {override_key(o) for o in ablation.variants.get(row["variant"], ())}
    return [o for o in row["overrides"] if override_key(o) not in own]


def nvs_grid(ablation: Ablation, jobs: list[Job], path: Path, rows_shown: int = 8) -> Path:
    """Image grid of held-out target-task frames, one row each: AV | GT-IH | one column per
    ``ablation.grid`` variant, synthesized by the transform its evaluation used (the job's cached
    model and ``nvs.sampler``; nothing trains)."""

    from synih import keys
    from synih.data.buffer import load_buffer
    from synih.images import image_grid, write_png
    from synih.stages.inputs import nvs_buffer
    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import stage_nvs
    from synih.transforms import SynthesisFactory

    synthesized = set(synthesized_views(ablation.views))
    by_variant = {j.variant: j for j in jobs if j.views in synthesized}
    columns, inputs = [], None
    for variant in ablation.grid:
        synth = settings_from(compose_config(by_variant[variant].overrides)).synth
        if inputs is None:
            frames = load_buffer(synth.demos.path).spaced_frames("valid", rows_shown)
            columns += [frames.get(keys.AV_IMAGE), frames.get(keys.IH_IMAGE)]
            inputs = frames.select(keys.AV_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW))
        factory = SynthesisFactory(str(stage_nvs(synth)), synth.sampler, synth.artifacts.device,
                                   out_hw=tuple(inputs.get(keys.AV_IMAGE).shape[-2:]))
        factory()
        synthesis = factory.transforms[-1]  # the synthesis itself (a reprojecting model's comes after ReprojectAgentView)
        model = synthesis.module.model.config
        own = inputs.clone()
        if model.av_warp:  # this synthesizer reads the agent view reprojected into the in-hand camera
            own.set(keys.AV_WARP, nvs_buffer(synth)[0].spaced_frames("valid", rows_shown).get(keys.AV_IMAGE))
        elif model.av_source_size:  # this synthesizer reads the agent view rendered finer
            own.set(keys.AV_IMAGE_NVS, nvs_buffer(synth)[0].spaced_frames("valid", rows_shown).get(keys.AV_IMAGE))
        columns.append(synthesis.module(own).get(keys.IH_IMAGE).cpu())
    return write_png(path, image_grid(columns))


def report(ablation: Ablation, jobs: list[Job], root: Path) -> list[Path]:
    """Write ``root/results.md``, ``results.csv`` and ``results.png`` (and ``nvs_metrics.png``
    where the synthesizers differ) from the jobs' results (tables and charts: synih.report)."""
    from synih import report as rep
    from synih import sweep_report as sw

    rows = result_rows(jobs, root)
    if not rows:
        raise FileNotFoundError(f"ablation {ablation.name}: no results.json under {root}/<job>/ yet")
    pose = ablation.plot == "line"
    table = sw.sweep_table(rows, ablation.title, {r["job"]: extra_overrides(ablation, r) for r in rows}, pose)
    write_text(root / "results.md", table + "\n")
    sw.write_sweep_csv(rows, root / "results.csv")
    if pose:
        sw.pose_error_plot(rows, root / "results.png", ablation.title)
    else:
        rep.grouped_bars(*sw.sweep_bars(rows), root / "results.png", title=ablation.title)
    written = [root / "results.md", root / "results.csv", root / "results.png"]
    if sw.synthesizer_plot(rows, root / "nvs_metrics.png", ablation.title):
        written.append(root / "nvs_metrics.png")
    print(table)
    return written


# ------------------------------------------------------------------------------------ entry
def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m synih.ablate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", help=f"the sweep: {', '.join(available())}")
    ap.add_argument("overrides", nargs="*", help="hydra overrides for every job (e.g. profile=smoke task=lift)")
    ap.add_argument("--out", default="outputs/ablation", help="jobs run in OUT/NAME/<job>/ (default: %(default)s)")
    ap.add_argument("--dry-run", action="store_true", help="print the jobs and exit")
    ap.add_argument("--force", action="store_true", help="rerun jobs that are done")
    ap.add_argument("--only", default=None, help="comma-separated variants to run (default: all)")
    ap.add_argument("--base", default=None, help="use this synthesizer for <base> instead of training the sweep's base")
    args = ap.parse_intermixed_args(argv)  # options may sit between the overrides
    ablation = load_ablation(args.name)
    only = args.only.split(",") if args.only else None
    root = Path(args.out) / ablation.name
    needs_base = ablation.uses_base(ablation.selected(only))
    if args.dry_run:
        jobs = ablation.jobs(args.overrides, base_dir=args.base, only=only)
        print(f"ablation {ablation.name}: {ablation.title}; {len(jobs)} jobs -> {root}/<job>/results.json")
        if needs_base and args.base is None:
            cmd = [sys.executable, str(project_dir() / "train.py"), *ablation.base_overrides(args.overrides)]
            print(f"  base (its model directory replaces {BASE_TOKEN}): {shlex.join(cmd)}")
        for job in jobs:
            print(f"  {job.name}: {shlex.join(job.command(root / job.name))}")
        return
    ablation.check_overrides(args.overrides)
    base_dir = args.base
    if needs_base and base_dir is None:
        base_dir = base_synthesizer(ablation, args.overrides)
    jobs = ablation.jobs(args.overrides, base_dir=base_dir, only=only)
    for job in jobs:
        run_job(job, root / job.name, force=args.force, out_root=root.parent)
    written = report(ablation, ablation.jobs(args.overrides), root)  # every variant done so far, run now or before
    if ablation.grid and all(v in {j.variant for j in jobs} for v in ablation.grid):
        import torch

        torch.set_num_threads(1)
        written.append(nvs_grid(ablation, jobs, root / "nvs_grid.png"))
        print(f"nvs_grid.png columns: AV | GT-IH | {' | '.join(ablation.grid)}")
    print("wrote " + ", ".join(str(p) for p in written))


if __name__ == "__main__":
    main()
