"""``python -m training all [--preset=smoke|full|paper] [--from=STAGE] [--ship=true|false]``: every stage in
order (space, augment, render, the two branches side by side, the joint head), then evaluate, then ship.

A stage already done with the same settings and inputs is kept; ``--from=augment|render|branches|joint``
starts there and keeps what comes before; ``--ship`` says whether to export the weights into ``resources/``
(default: only for ``full``).

Presets
-------
smoke : a small dataset (about 5000 bodies rendered, 400 training samples) and a minute of training a branch;
        checks the pipeline end to end (writes under ``runs/smoke``, ships nothing unless ``--ship=true``).
full  : the CPU preset that ships: the ~145k dataset (its lateral masks the whole side silhouette), both
        branches trained from random init side by side on the two cores (one thread each), the descriptors
        (every frontal mask read mirrored too), then the joint head (a ridge fit with readouts and a residual
        MLP). Measured from nothing (twenty-second session, MODEL_CARD.md): 105 min on a 2-core CPU with
        bf16 units, where it gave the shipped v18 weights again to within 0.05 mm; about 4.5 h estimated on
        one without (every stage 2-3 times slower).
paper : the paper's exact stride-1 networks and three-layer joint head (for a GPU: ``scripts/train_paper_gpu.sh``;
        ``--ship=true`` to ship). Its report and figures go to ``runs/paper/eval``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

from shapemask_studio.core.errors import ShapeMaskError
from training.config import REPO, _coerce, git_commit, repo_relative
from training.train import EXIT_INCOMPLETE, StopRequest

PRESETS = {
    "smoke": {
        "space": None,  # uses the existing body space and population
        "augment": {"n_interp": 60, "n_gauss": 200, "n_segmerge": 100, "n_gan": 100, "n_anny": 100, "gan_steps": 200,
                    "out_dir": "runs/smoke/augment"},
        "render": {"out_dir": "runs/smoke/dataset", "bodies": "runs/smoke/augment/bodies.npz", "limit": 0},
        "branch": {"epochs": 1.0, "val_every": 100, "val_limit": 100, "limit": 400, "workers": 0},
        "joint": {},
        "evaluate": {"synthetic_limit": 100, "realworld_limit": 60, "other_renderer": True, "nn_baseline": True,
                     "out_dir": "runs/smoke/eval", "figures_dir": "runs/smoke/eval"},
        "root": "runs/smoke",
    },
    "full": {
        "space": {},
        "augment": {},
        "render": {},
        # 4.3223 epochs of the ~120k samples an epoch lists: 8100 steps, as 10 epochs did before the anny scheme grew
        "branch": {"epochs": 4.3223, "workers": 0, "threads": 1},
        "joint": {},  # the ridge head (JointConfig.linear): one closed-form fit
        "evaluate": {},
        "root": "runs",
    },
    "paper": {
        "space": None,
        "augment": None,
        "render": None,
        "branch": {"preset": "paper", "epochs": 30.0, "batch": 128, "workers": 8, "threads": 8},
        # the paper's head: three trained layers over the two plain descriptors
        "joint": {"linear": False, "residual": 0, "profiles": False, "outline": False, "front_mirror": False,
                  "epochs": 100},
        # its own report and figures: not the shipped (full) preset's runs/eval and docs/figures
        "evaluate": {"out_dir": "runs/paper/eval", "figures_dir": "runs/paper/eval"},
        "root": "runs/paper",
    },
}


def _branch(kwargs: dict) -> None:
    from training.train import BranchConfig, run_branch

    try:
        run_branch(BranchConfig(**kwargs))
    except ShapeMaskError as exc:  # (said as the stage command says it, not as a traceback of this process)
        raise SystemExit(f"training train-branch --view={kwargs.get('view')}: error: {exc}") from None


def _run_record(path: Path, view: str, res: Path) -> tuple[dict, str]:
    """What made a branch named by a run folder or a shipped weights file: (the run's record: stage, config,
    the commit it trained at; the run's name). For a weights file that ``res``'s manifest lists (the same
    hash), the run and commit that entry names; for another, its own config and the commit that exported it."""
    if path.is_dir():
        return json.loads((path / "config.json").read_text()), repo_relative(path)
    import torch

    from shapemask_studio.core.resources import sha256_of

    manifest = res / "manifest.json"
    entries = json.loads(manifest.read_text())["artefacts"].values() if manifest.exists() else ()
    sha = sha256_of(path)
    entry = next((e for e in entries if e.get("sha256") == sha), None)
    if entry is not None and entry.get("run_commit") and len(entry.get("runs", ())) == 3:
        return ({"stage": entry["stage"], "config": entry["config"], "commit": entry["run_commit"]},
                entry["runs"][("frontal", "lateral").index(view)])
    ck = torch.load(path, map_location="cpu", weights_only=True)  # (export_weights checked what it is)
    return {"stage": "train-branch", "config": ck["config"], "commit": ck.get("commit", "unknown")}, repo_relative(path)


def _joint_record(joint_run: Path) -> dict:
    """What made the joint head in ``joint_run/ckpt.pt``: its own config (a later run cut off before it saved
    a head has left its config.json, of a head that is not there) and the commit that fitted it."""
    import torch

    record = json.loads((joint_run / "config.json").read_text())
    ck = torch.load(joint_run / "ckpt.pt", map_location="cpu", weights_only=True)
    config = json.loads(json.dumps(ck.get("config"), default=str))  # (as config.json holds it)
    if config is not None and config != record.get("config"):
        record = {"stage": "train-joint", "config": config, "commit": ck.get("commit", "unknown")}
    return record


def _done(out_dir: Path, stage: str, key: dict, outputs: tuple[Path, ...]) -> bool:
    """Whether ``stage`` (one that does not resume by itself: space, augment) ran to its end into ``out_dir``
    with these settings and inputs (``key``) and its outputs are there as it wrote them (their sha256: a stage
    run alone since, into the same folder, has replaced them): `all`, run again after a cut-off, then goes on
    from where it stopped instead of making them again (space and augment: about 10 min)."""
    from shapemask_studio.core.resources import sha256_of

    marker = out_dir / f".{stage}_done.json"
    try:
        done = json.loads(marker.read_text()) if marker.is_file() else None
    except (OSError, ValueError):
        done = None
    if not isinstance(done, dict) or done.get("key") != json.loads(json.dumps(key, default=str)):
        return False
    written = done.get("outputs", {})
    if set(written) != {repo_relative(p) for p in outputs} or not all(
            path.is_file() and sha256_of(path) == written[repo_relative(path)] for path in outputs):
        print(f"all: {stage}'s outputs changed since it ran ({repo_relative(out_dir)}): making them again")
        return False
    print(f"all: {stage} done already with these settings ({repo_relative(out_dir)}), kept; delete "
          f"{repo_relative(marker)} to make it again")
    return True


def _mark_done(out_dir: Path, stage: str, key: dict, outputs: tuple[Path, ...]) -> None:
    from shapemask_studio.core.resources import sha256_of

    record = {"key": key, "outputs": {repo_relative(p): sha256_of(p) for p in outputs}}
    (out_dir / f".{stage}_done.json").write_text(json.dumps(record, indent=1, default=str))


@dataclass(frozen=True)
class ShipConfig:
    """``python -m training ship``: the runs (or shipped weights files) to export into ``resources/``."""

    frontal_run: str = "runs/branch_frontal_cpu"
    lateral_run: str = "runs/branch_lateral_cpu"
    joint_run: str = "runs/joint"
    preset: str = ""  # the branches' own preset (cpu, paper); a preset given that is not theirs is refused
    eval_report: str = ""  # the evaluation of these weights, shipped beside them (none: the old one is removed)


def run_ship(cfg: ShipConfig) -> None:
    ship(*(Path(p).resolve() for p in (cfg.frontal_run, cfg.lateral_run, cfg.joint_run)), cfg.preset,
         Path(cfg.eval_report).resolve() if cfg.eval_report else None)


def ship(frontal_run: Path, lateral_run: Path, joint_run: Path, preset: str, eval_report: Path | None = None,
         resources: Path | None = None) -> None:
    """Copy the trained nets into ``resources/weights`` (``resources``: another folder, for tests) and record
    them in its manifest. A branch may be named by its run folder or by a shipped weights file (e.g. the
    branch shipped already, under a new joint head)."""
    import torch

    from training.manifest import record_artefact
    from training.train import export_weights

    res = resources or REPO / "resources"
    if eval_report is not None and not eval_report.is_file():  # (a typo removed the shipped report)
        raise ShapeMaskError(f"--eval_report {eval_report}: no such file; nothing was shipped")
    commit = git_commit()  # (before the files change: the export's commit, as the weights files record it)
    # (read before the export, which may replace the very weights file a branch is named by)
    records = {name: _run_record(run, name, res) for name, run in (("frontal", frontal_run), ("lateral", lateral_run))}
    records["joint"] = _joint_record(joint_run), repo_relative(joint_run)
    export_weights(frontal_run, lateral_run, joint_run, res / "weights", preset)
    preset = torch.load(res / "weights" / "joint.pt", weights_only=True)["preset"]  # (the runs' own, where not given)
    extra = {"preset": preset, "runs": [records[name][1] for name in ("frontal", "lateral", "joint")]}
    if eval_report is not None:  # shipped beside the weights it describes
        shutil.copyfile(eval_report, res / "eval_report.json")
        extra["evaluation"] = "resources/eval_report.json"
    elif (res / "eval_report.json").exists():  # it described the weights just replaced
        (res / "eval_report.json").unlink()
        print("ship: no evaluation given; the previous resources/eval_report.json was removed "
              "(it described the weights replaced)")
    joint_cfg = records["joint"][0]
    for name in ("frontal", "lateral", "joint"):
        cfg = records[name][0]
        more = dict(extra, run_commit=cfg.get("commit", "unknown"))  # the commit the run trained at
        if name != "joint" and torch.load(res / "weights" / f"{name}.pt", weights_only=True)["args"].get("readout"):
            # (its readout was fitted with the joint head: that run's config and commit too)
            more["readout"] = {"stage": joint_cfg["stage"], "config": joint_cfg["config"],
                               "commit": joint_cfg["commit"]}
        record_artefact(res, f"weights/{name}.pt", cfg["stage"], cfg["config"], more, commit=commit)


def run_all(args: list[str]) -> None:
    preset = "full"
    ship_flag = None
    start = "space"
    rest = []
    for a in args:
        if a.startswith("--from="):
            start = a.split("=", 1)[1]
        elif a.startswith("--preset="):
            preset = a.split("=", 1)[1]
        elif a == "--preset":
            continue
        elif a.startswith("--ship="):
            try:
                ship_flag = _coerce(a.split("=", 1)[1], bool)
            except ValueError:
                raise SystemExit(f"{a}: expected --ship=true or --ship=false") from None
        elif a in PRESETS:
            preset = a
        else:
            rest.append(a)
    if preset not in PRESETS:
        raise SystemExit(f"unknown preset {preset!r}; choose {', '.join(PRESETS)}")
    if rest:
        raise SystemExit(f"`all` takes --preset, --from and --ship only; run single stages for other options: {rest}")
    order = ("space", "augment", "render", "branches", "joint")
    if start not in order:
        raise SystemExit(f"--from must be one of {', '.join(order)}")
    p = {k: (None if k in order[:order.index(start)] and k in ("space", "augment", "render") else v)
         for k, v in PRESETS[preset].items()}
    skip_branches = order.index(start) > order.index("branches")
    root = p["root"]
    if p["space"] is not None:
        from training.space import SpaceConfig, run

        from training.space import DETAIL_FILE

        cfg = SpaceConfig(**p["space"])
        key = {"config": asdict(cfg)}
        outputs = (REPO / cfg.resources_dir / "body_space.npz", REPO / cfg.out_dir / "population.npz",
                   REPO / cfg.out_dir / DETAIL_FILE)
        if not _done(REPO / cfg.out_dir, "space", key, outputs):
            run(cfg)
            _mark_done(REPO / cfg.out_dir, "space", key, outputs)
    if p["augment"] is not None:
        from shapemask_studio.core.resources import sha256_of
        from training.augment.pipeline import AugmentConfig, run

        cfg = AugmentConfig(**p["augment"])
        key = {"config": asdict(cfg), "population_sha256": sha256_of(REPO / cfg.population),
               "body_space_sha256": sha256_of(REPO / cfg.body_space)}
        outputs = (REPO / cfg.out_dir / "bodies.npz",)
        if not _done(REPO / cfg.out_dir, "augment", key, outputs):
            run(cfg)
            _mark_done(REPO / cfg.out_dir, "augment", key, outputs)
    data = (p["render"] or PRESETS[preset]["render"] or {}).get("out_dir", "data/dataset")
    if p["render"] is not None:
        from training.dataset import RenderConfig, run

        run(RenderConfig(**p["render"]))
    runs = {v: f"{root}/branch_{v}_{p['branch'].get('preset', 'cpu')}" for v in ("frontal", "lateral")}
    # The two branches share nothing: train them side by side, one process (and core) each.
    ctx = mp.get_context("spawn")
    if skip_branches:
        procs_views = ()
    else:
        procs_views = ("frontal", "lateral")
    procs = [ctx.Process(target=_branch, args=({**p["branch"], "view": v, "data": data, "run_dir": runs[v]},))
             for v in procs_views]
    for pr in procs:
        pr.start()

    def pass_on(signum: int) -> None:
        # (a Ctrl-C reaches the branches' processes too, a `kill` this one alone; one that reaches a branch
        # twice at once is taken as one)
        for pr in procs:
            if pr.is_alive():
                os.kill(pr.pid, signum)

    with StopRequest(pass_on) as request:  # (the branches save where they stop; a second signal stops them all)
        for pr in procs:
            pr.join()
    if request.signal:
        raise KeyboardInterrupt  # (each branch said where it stopped, saved)
    for pr in procs:
        if pr.exitcode == EXIT_INCOMPLETE:
            raise SystemExit("branch training stopped before its end (--max_minutes): run the same command "
                             "again to resume")
        if pr.exitcode:
            raise SystemExit(f"branch training failed (exit {pr.exitcode})")
    from training.train import FeatureConfig, JointConfig, run_features, run_joint

    feats = f"{root}/features/features.npz"
    run_features(FeatureConfig(data=data, frontal_run=runs["frontal"], lateral_run=runs["lateral"], out=feats,
                               limit=p["branch"].get("limit", 0)))
    run_joint(JointConfig(features=feats, run_dir=f"{root}/joint", **p["joint"]))
    weights = f"{root}/weights"
    from training.train import export_weights

    export_weights(REPO / runs["frontal"], REPO / runs["lateral"], REPO / f"{root}/joint", REPO / weights,
                   p["branch"].get("preset", "cpu"))
    from training.evaluate import EvalConfig, run as evaluate

    shipping = ship_flag if ship_flag is not None else preset == "full"
    ev = {"data": data, "weights": weights, **p["evaluate"]}
    if not shipping:
        # docs/figures shows the shipped weights: a run that ships nothing keeps its figures beside its report
        ev.setdefault("figures_dir", ev.get("out_dir", EvalConfig.out_dir))
    evaluate(EvalConfig(**ev))
    if shipping:
        ship(REPO / runs["frontal"], REPO / runs["lateral"], REPO / f"{root}/joint", p["branch"].get("preset", "cpu"),
             REPO / ev.get("out_dir", "runs/eval") / "report.json")
