"""Staged training (paper): each branch alone, then the joint head on frozen descriptors.

``python -m training train-branch --view=frontal``  (and ``--view=lateral``)
``python -m training extract-features``
``python -m training train-joint``  (since v10 by default one layer fitted in closed form as a
ridge regression over the descriptors and both masks' coverage profiles, since v11 their outline
readings too; ``--linear=false --residual=0`` trains the paper's three layers; since v12 it also fits
FrontalNet's and LateralNet's readouts from the same normal equations, ``--readouts=false`` not; since
v15 a small MLP trained on what the ridge leaves corrects the joint head, ``--residual=0`` not)

Each run directory (``runs/<name>/``) keeps ``config.json`` (config, commit,
seed), ``ckpt.pt`` (model args, weights, optimizer, step: a cut-off run resumes
from it), ``log.csv`` and ``curves.png``. The same commands run under
``torchrun --nproc_per_node=N`` (DDP; gloo on CPU, nccl on GPU).

Loss (paper): ``(1 - l) |phi - phi_s|^2 + l |Omega (phi - phi_s)|^2 / N`` with l
rising from 0. We regress whitened coefficients ``w = phi / sigma``, so the
first term weighs every component alike, and the second is the true mean
squared vertex displacement: with an orthonormal Omega it equals
``sum_i sigma_i^2 (w_i - w_s,i)^2 / N``, which we divide by its value for the
mean body (``sum sigma^2 / N``) so that both terms start near 1.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from shapemask_studio.core.body_space import MM_PER_UNIT, BodySpace
from shapemask_studio.core.inference import WEIGHTS_FORMAT
from shapemask_studio.core.nets import (DESCRIPTOR, OUTLINE, PROFILE, STANDARDIZED_CLIP, Branch, BranchArgs, JointArgs,
                                        JointMaskNet, branch_args, fast_bf16_cpu, front_descriptors, mask_outline,
                                        mask_profiles)
from shapemask_studio.core.resources import sha256_of
from training.config import REPO, git_commit, single_process_refusal, torchrun_world, write_run_record
from training.dataset import oversampled
from training.inputs import load_npz

VIEW_OF = {"frontal": "front", "lateral": "lateral"}


# ------------------------------------------------------------------ helpers
def lr_at(step: int, total: int, base: float, warmup: int) -> float:
    """Linear warm-up then cosine decay to 5% of ``base``."""
    if step < warmup:
        return base * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


def lam_at(step: int, total: int, lam_max: float, ramp: float) -> float:
    """The paper's l: 0 at first, rising linearly to ``lam_max`` over ``ramp`` of training."""
    return lam_max * min(1.0, step / max(1.0, ramp * total))


def shape_loss(pred: torch.Tensor, target: torch.Tensor, sigma2: torch.Tensor, lam: float) -> torch.Tensor:
    """(B, k) whitened prediction and target -> scalar loss (see the module docstring)."""
    d2 = (pred - target) ** 2
    coeff_term = d2.mean(dim=1)
    vertex_term = (d2 * sigma2).sum(dim=1) / sigma2.sum()
    return ((1 - lam) * coeff_term + lam * vertex_term).mean()


def mean_vertex_mm(pred_w: torch.Tensor, true_w: torch.Tensor, space: BodySpace, sigma: torch.Tensor) -> torch.Tensor:
    """(B,) mean per-vertex Euclidean error in mm at 1.70 m from whitened coefficients."""
    d = ((pred_w - true_w) * sigma).float()
    v = (d @ torch.as_tensor(space.basis.reshape(space.n_components, -1))).reshape(len(d), -1, 3)
    return v.norm(dim=2).mean(dim=1) * MM_PER_UNIT


def _dist():
    """(rank, world, is_distributed) from torchrun's environment, initializing the group."""
    world = torchrun_world()
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = int(os.environ.get("RANK", "0"))
    return rank, world, world > 1


def _device() -> torch.device:
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)  # (so that NCCL's collectives, e.g. the final barrier, use this GPU too)
        return torch.device("cuda", local)
    return torch.device("cpu")


def _single_process(stage: str) -> None:
    """Refuse a stage that is one process (all but train-branch) started under torchrun, for the callers of the
    Python API (the stage command says it before this)."""
    why = single_process_refusal(stage)
    if why:
        raise SystemExit(f"{why}: start it without torchrun")


#: BranchConfig keys that a resumed run may change (they do not change what is trained)
RESUME_FREE = ("run_dir", "workers", "threads", "val_every", "val_limit", "max_minutes", "max_steps")
#: exit status of a stage stopped before its end (``--max_minutes``, ``--max_steps``): run it again to resume
EXIT_INCOMPLETE = 75
#: where a joint head's epochs are saved while it is fitted (gone once its ckpt.pt is written)
JOINT_PARTIAL = "fit_partial.pt"


class StopRequest:
    """SIGINT (Ctrl-C) and SIGTERM while the block runs: the first is noted (``signal``: its name) for the loop to
    stop after the step under way and save there, as ``--max_minutes`` does; a second (a second or more later)
    stops at once, unsaved (KeyboardInterrupt). ``on_first(signum)``: also called on the first (``all`` passes it
    on to the branches' processes). The handlers before the block are put back after it; off the main thread
    (where Python takes no signals) it does nothing."""

    def __init__(self, on_first: Callable[[int], None] | None = None):
        self.signal: str | None = None
        self._on_first, self._old, self._at = on_first, {}, 0.0
        self._pid = os.getpid()

    def __enter__(self) -> "StopRequest":
        self._pid = os.getpid()  # (loader workers forked in the block inherit the handler: they leave it to this one)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if os.getpid() != self._pid:  # (a loader worker: Ctrl-C reaches the whole group; the trainer says it once)
            return
        if self.signal is not None:
            # (one within a second of the first is the same request: a signal to the whole process group that
            # ``all`` also passes on to the branches)
            if time.monotonic() - self._at > 1.0:
                raise KeyboardInterrupt
            return
        self.signal, self._at = signal.Signals(signum).name, time.monotonic()
        print(f"\n{self.signal}: stopping after the step under way to save it (send it again to stop at once, "
              "unsaved)", file=sys.stderr, flush=True)
        if self._on_first is not None:
            self._on_first(signum)

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():  # (None: a handler not set from Python; the default stands for it)
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        self._old = {}


def _fingerprint(cfg, data_dir: Path, world: int = 1) -> dict:
    """What a branch run trains: its config (less RESUME_FREE), its dataset (its bodies, and how their masks were
    rendered: ``render_key.json``), its body space, and the number of processes (a step is a batch per process)."""
    keys = {k: v for k, v in asdict(cfg).items() if k not in RESUME_FREE}
    # The perturbations are drawn from one stream per loader worker: resumed with another number of workers
    # (0 and 1 are the same one stream) the run trains on other masks than it began on.
    keys["perturbation_streams"] = max(1, int(getattr(cfg, "workers", 0)))
    from training.dataset import lateral_layout_of

    layout = lateral_layout_of(data_dir)  # (meta.npz holds the bodies, not what their lateral masks show)
    return {"config": keys, **_dataset_key(data_dir),
            "body_space_sha256": sha256_of(REPO / "resources" / "body_space.npz"), "world_size": int(world),
            **({"lateral_layout": layout} if layout != "paper" else {})}


def _dataset_key(data_dir: Path) -> dict:
    """What a dataset folder holds, for a run made from it: its bodies (``meta.npz``'s sha256) and how their masks
    were rendered (``render_key.json``); None for either where it is not there."""
    from training.dataset import RENDER_KEY

    meta, render_key = data_dir / "meta.npz", data_dir / RENDER_KEY
    return {"data_sha256": sha256_of(meta) if meta.exists() else None,
            "render_key": json.loads(render_key.read_text()) if render_key.exists() else None}


def _check_resume(ck: dict, fingerprint: dict, ckpt_path: Path) -> None:
    """Refuse to resume a checkpoint of another run (other settings, dataset, masks, body space or number of
    processes)."""
    old = ck.get("fingerprint")
    if old is None:  # a checkpoint from before fingerprints: compare what it recorded
        old = {"config": {k: v for k, v in (ck.get("config") or {}).items() if k not in RESUME_FREE}}
    diffs = [f"{k}: {old['config'].get(k)!r} -> {v!r}" for k, v in fingerprint["config"].items()
             if k in old["config"] and old["config"][k] != v]
    for key, what in (("data_sha256", "the dataset"), ("body_space_sha256", "the body space")):
        if old.get(key) and fingerprint.get(key) and old[key] != fingerprint[key]:
            diffs.append(f"{what} changed")
    was, now = old.get("render_key"), fingerprint.get("render_key")
    if was and now and was != now:
        diffs.append("how the dataset's masks were rendered changed ("
                     + ", ".join(k for k in sorted({*was, *now}) if was.get(k) != now.get(k)) + ")")
    if old.get("lateral_layout", "paper") != fingerprint.get("lateral_layout", "paper"):
        diffs.append(f"lateral layout {old.get('lateral_layout', 'paper')!r} -> "
                     f"{fingerprint.get('lateral_layout', 'paper')!r}")
    if int(old.get("world_size", 1)) != fingerprint.get("world_size", 1):  # (before it was recorded: one process)
        diffs.append(f"processes {old.get('world_size', 1)} -> {fingerprint.get('world_size', 1)} (a step is a "
                     "batch per process: the schedule would change)")
    if diffs:
        raise SystemExit(f"{ckpt_path} is a checkpoint of another run ({'; '.join(diffs)}): choose another "
                         "--run_dir, or delete it to start over")


def _lock_run_dir(run_dir: Path):
    """An exclusive lock on a branch or joint run's folder, held while the returned file stays open: a second
    trainer on the same folder (the same command started twice) is refused instead of writing the same
    checkpoint."""
    import fcntl

    key = run_dir.resolve()
    if key in _RUN_LOCKS:  # (this process trained it before: a resume within one process)
        return _RUN_LOCKS[key]
    run_dir.mkdir(parents=True, exist_ok=True)
    fh = open(run_dir / ".lock", "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise SystemExit(f"{run_dir} is being trained by another process: wait for it, or stop it first") from None
    _RUN_LOCKS[key] = fh
    return fh


_RUN_LOCKS: dict = {}  #: the run folders this process trains, and their locks (they go with the process)


def _load_checkpoint(path: Path, device="cpu", keys=("model", "step")) -> dict:
    """A run's ``ckpt.pt`` (tensors and plain data only), or a clear error where it is cut off or not one."""
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # (a truncated file, another format: torch raises several kinds)
        raise SystemExit(f"{path} cannot be read as a checkpoint ({type(exc).__name__}): it is cut off or not one; "
                         "delete it to start that run over") from exc
    if not isinstance(ck, dict) or any(k not in ck for k in keys):
        raise SystemExit(f"{path} is not a checkpoint of this pipeline's")
    return ck


def _log_up_to(path: Path, step: int) -> None:
    """Drop a log's rows past ``step`` (a run killed between two checkpoints logged steps that its resume takes
    again: its curves would show them twice)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    keep = [r for r in rows if r.get("step", "").isdigit() and int(r["step"]) <= step]
    if len(keep) < len(rows) and rows:
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, list(rows[0]))
            writer.writeheader()
            writer.writerows(keep)


def save_atomic(obj, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def plot_curves(log_path: Path, out_png: Path, keys=("train_loss", "val_mm")) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5))
    for ax, k in zip(np.atleast_1d(axes), keys):
        pts = [(float(r["step"]), float(r[k])) for r in rows if r.get(k) not in (None, "")]
        if pts:
            ax.plot(*zip(*pts))
        ax.set_xlabel("step")
        ax.set_ylabel(k)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------ branch stage
@dataclass(frozen=True)
class BranchConfig:
    view: str = "frontal"  # frontal | lateral
    preset: str = "cpu"  # cpu (default, shipped) | paper (the paper's exact stride-1 net, for a GPU)
    data: str = "data/dataset"
    run_dir: str = ""  # default runs/branch_<view>_<preset>
    epochs: float = 4.3223  # 8100 steps over the default dataset (~120k samples an epoch)
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 300
    lam_max: float = 0.8  # final weight of the vertex term
    lam_ramp: float = 0.5  # fraction of training over which l rises from 0
    perturb: bool = True  # mask perturbation for robustness
    # the share of training masks made through the evaluation's hand-drawn-like route
    # (training.perturb.HAND_DRAWN) instead of the training perturbations (0: none, the shipped branches)
    hand_drawn_share: float = 0.0
    oversample_base: int = 3  # each real (base) body is seen this many times an epoch
    amp: str = "auto"  # bf16 autocast: auto (where the CPU has bf16 units, or on a GPU) | on | off
    workers: int = 1  # DataLoader worker processes
    threads: int = 1  # torch intra-op threads per process
    val_every: int = 500
    val_limit: int = 1000
    limit: int = 0  # use only the first N training samples (tests)
    max_minutes: float = 0.0  # stop (and checkpoint) after this long; 0 = no limit
    max_steps: int = 0  # stop (and checkpoint) after this many steps in this call; 0 = no limit
    # start from trained weights instead of the paper's random init: a branch run's folder, or a shipped
    # weights file of the view (e.g. resources/weights/frontal.pt; its readout is left out). Fine-tuning,
    # e.g. a lateral branch of one lateral layout on masks of another. "" = random init.
    init: str = ""
    seed: int = 0


def use_bf16(mode: str, device: torch.device) -> bool:
    """Whether to train under bf16 autocast (2-2.5x faster on CPUs with AMX / AVX-512 bf16)."""
    if mode not in ("auto", "on", "off"):
        raise SystemExit("--amp must be auto, on or off")
    if mode != "auto":
        return mode == "on"
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return fast_bf16_cpu()


def _loader(ds, batch, shuffle, workers, seed, distributed):
    sampler = None
    if distributed:
        sampler = torch.utils.data.distributed.DistributedSampler(ds, shuffle=shuffle, seed=seed)
    g = torch.Generator().manual_seed(seed)
    # Not persistent: each epoch's workers take a fresh copy of the dataset, with its epoch set
    # (MaskDataset.set_epoch), so that the order and the perturbations of an epoch depend on it alone.
    return torch.utils.data.DataLoader(
        ds, batch_size=batch, shuffle=shuffle and sampler is None, sampler=sampler, num_workers=workers,
        drop_last=shuffle, generator=g,
    ), sampler


def branch_checkpoint(path: Path, view: str, option: str = "--init") -> dict:
    """A ``view`` branch (frontal, lateral) as train-branch's checkpoint holds it (``model``, ``args``,
    ``config``, ``step``, ``total``, and a lateral branch's ``lateral_layout``): a branch run's folder, or a
    shipped weights file of that view, less the readout its joint stage fitted onto it (a new joint head
    fits its own). ``option``: the command-line option that named it, for the errors."""
    if path.is_dir():
        if not (path / "ckpt.pt").is_file():
            raise SystemExit(f"{option} {path}: a folder without a ckpt.pt (not a train-branch run, or not begun)")
        return _load_checkpoint(path / "ckpt.pt")
    if not path.exists():
        raise SystemExit(f"{option} {path}: no such run folder or weights file")
    try:
        start = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 (not a file torch reads safely: say which)
        raise SystemExit(f"{option} {path}: not a branch run folder nor a weights file ({e})") from None
    if not isinstance(start, dict) or start.get("kind") != "branch" or start.get("view") != view:
        found = start if isinstance(start, dict) else {}
        raise SystemExit(f"{option} {path}: not a {view} branch's weights "
                         f"(kind {found.get('kind')!r}, view {found.get('view')!r})")
    if start.get("body_space_sha256") != sha256_of(REPO / "resources" / "body_space.npz"):
        raise SystemExit(f"{option} {path} was made for another body space than resources/body_space.npz: "
                         "its coefficients would mean other bodies")
    return {"model": {k: v for k, v in start["state_dict"].items() if not k.startswith("readout")},
            "args": {**start["args"], "readout": False, "readout_mirror": False},
            "config": start["config"], "step": start["step"], "total": start["step"],
            **({"lateral_layout": start.get("lateral_layout", "paper")} if view == "lateral" else {})}


def _require_finished(ck: dict, run, option: str) -> None:
    """Refuse a branch run stopped before its end (``--max_steps``, ``--max_minutes``, cut off) as a later
    stage's input: its descriptors are of a half-trained branch."""
    if ck.get("total") is not None and ck["step"] < ck["total"]:
        raise SystemExit(f"{option} {run} stopped at step {ck['step']} of {ck['total']}: finish its training "
                         "(run train-branch again) first")


def branch_identity(ck: dict) -> str:
    """A digest of a branch's trained tensors (``branch_checkpoint``'s ``model``, its readout left out): which
    branch the descriptors of a features file, and so a joint head, were made by."""
    digest = hashlib.sha256()
    for key in sorted(ck["model"]):
        if not key.startswith("readout"):
            digest.update(key.encode())
            digest.update(ck["model"][key].detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _check_hand_drawn_share(share: float) -> None:
    """train-branch's and extract-features's ``--hand_drawn_share``: a share of the masks, 0 to 1."""
    if not 0.0 <= share <= 1.0:
        raise SystemExit(f"--hand_drawn_share must be between 0 and 1, not {share}")


def _init_state(path: Path, args: BranchArgs, view: str) -> dict:
    """``--init`` for a branch of ``view`` (frontal, lateral): the trained state of a branch run's folder, or
    of a shipped weights file of the same preset and view (``branch_checkpoint``)."""
    start = branch_checkpoint(path, view)
    found = start.get("args", {})
    # (a checkpoint from before a field was added: its default)
    if BranchArgs(**{**found, "readout": args.readout, "readout_mirror": args.readout_mirror}) != args:
        raise SystemExit(f"{path} is another network ({found}); --init needs a branch of the same preset and view")
    return start["model"]


def run_branch(cfg: BranchConfig) -> Path:
    from training.dataset import MaskDataset

    if cfg.view not in VIEW_OF:
        raise SystemExit("--view must be frontal or lateral")
    rank, world, distributed = _dist()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = _device()
    run_dir = REPO / (cfg.run_dir or f"runs/branch_{cfg.view}_{cfg.preset}")
    space = BodySpace.load()
    sigma = torch.as_tensor(space.sigma)
    sigma2 = (sigma ** 2).to(device)
    view = VIEW_OF[cfg.view]
    _check_hand_drawn_share(cfg.hand_drawn_share)
    train_ds = MaskDataset(REPO / cfg.data, 0, views=(view,), perturb=(cfg.seed + 1000 * rank) if cfg.perturb else None,
                           sigma=space.sigma, limit=cfg.limit, oversample_base=cfg.oversample_base,
                           hand_drawn_share=cfg.hand_drawn_share)
    val_ds = MaskDataset(REPO / cfg.data, 1, views=(view,), perturb=None, sigma=space.sigma, limit=cfg.val_limit)
    loader, sampler = _loader(train_ds, cfg.batch, True, cfg.workers, cfg.seed, distributed)
    args = branch_args(cfg.preset, view)
    model = Branch(args).to(device, memory_format=torch.channels_last)
    bf16 = use_bf16(cfg.amp, device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if len(loader) == 0:  # (every batch dropped as incomplete: the loop would never take a step)
        raise SystemExit(f"{cfg.data}: {len(train_ds)} training samples{' per process' if distributed else ''}, "
                         f"fewer than one batch of {cfg.batch}: use a smaller --batch or more data")
    steps_per_epoch = len(loader)
    total = int(cfg.epochs * steps_per_epoch)
    step = 0
    ckpt_path = run_dir / "ckpt.pt"
    if rank == 0:
        _lock_run_dir(run_dir)  # (held until this process ends)
    fingerprint = _fingerprint(cfg, REPO / cfg.data, world)
    ck = None
    if ckpt_path.exists():
        ck = _load_checkpoint(ckpt_path, device)
        _check_resume(ck, fingerprint, ckpt_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        step = int(ck["step"])
        if step >= total:
            if rank == 0:
                print(f"{run_dir.name}: trained to its end already (step {step}/{total}), kept; delete its "
                      "ckpt.pt to train it again")
            return run_dir
        if rank == 0:
            print(f"resuming {run_dir.name} at step {step}/{total}")
    elif cfg.init:
        model.load_state_dict(_init_state(REPO / cfg.init, args, cfg.view))
    if rank == 0 and step < total:  # (after the check: a run refused, or finished already, keeps its record)
        write_run_record(run_dir, "train-branch", cfg, resumed=ck is not None)
    ddp = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
    log_path = run_dir / "log.csv"
    new_log = not log_path.exists() or step == 0
    if rank == 0 and not new_log:
        _log_up_to(log_path, step)
    logf = open(log_path, "w" if new_log else "a", newline="") if rank == 0 else None
    writer = csv.DictWriter(logf, ["step", "lr", "lam", "train_loss", "val_mm", "seconds"]) if logf else None
    if writer and new_log:
        writer.writeheader()
    t0 = time.time()
    first_step = step
    epoch = step // steps_per_epoch
    bar = tqdm(total=total, initial=step, desc=f"{cfg.view}", disable=rank != 0,
               mininterval=0.1 if sys.stderr.isatty() else 30)
    running = None

    def checkpoint():
        if rank == 0:
            save_atomic({"model": model.state_dict(), "optim": opt.state_dict(), "step": step, "total": total,
                         "args": asdict(args), "config": asdict(cfg), "fingerprint": fingerprint,
                         **({"lateral_layout": train_ds.lateral_layout} if view == "lateral" else {})}, ckpt_path)

    stop = False
    with StopRequest() as request:  # (the loop and its last checkpoint: a Ctrl-C stops it at a step and saves)
        while step < total and not stop:
            # An epoch's order and perturbations depend on (seed, epoch) only: a resumed run sees what an
            # uncut one would have seen (with workers=0 exactly; with workers, per worker).
            if sampler is not None:
                sampler.set_epoch(epoch)
            else:
                loader.generator.manual_seed(cfg.seed + epoch)
            train_ds.set_epoch(epoch)
            model.train()
            skip = step % steps_per_epoch  # resume mid-epoch at roughly the right place
            for i, (mask, target) in enumerate(loader):
                if i < skip:
                    continue
                lr = lr_at(step, total, cfg.lr, cfg.warmup_steps)
                for g in opt.param_groups:
                    g["lr"] = lr
                lam = lam_at(step, total, cfg.lam_max, cfg.lam_ramp)
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                    pred = ddp(mask.to(device, memory_format=torch.channels_last))
                loss = shape_loss(pred.float(), target.to(device), sigma2, lam)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
                bar.update(1)
                # (refresh=False: the bar draws at its own pace, every 30 s in a log, not each step)
                bar.set_postfix(loss=f"{running:.4f}", lam=f"{lam:.2f}", refresh=False)
                row = None
                if step % 50 == 0 and writer:
                    row = {"step": step, "lr": f"{lr:.2e}", "lam": f"{lam:.3f}", "train_loss": f"{running:.5f}",
                           "val_mm": "", "seconds": f"{time.time() - t0:.0f}"}
                if step % cfg.val_every == 0 or step == total:
                    val = evaluate_branch(model, val_ds, space, device)
                    if writer:
                        row = row or {"step": step, "lr": f"{lr:.2e}", "lam": f"{lam:.3f}",
                                      "train_loss": f"{running:.5f}", "seconds": f"{time.time() - t0:.0f}"}
                        row["val_mm"] = f"{val:.3f}"
                        bar.write(f"step {step}: val mean vertex error {val:.2f} mm")
                    checkpoint()
                    model.train()
                if row and writer:
                    writer.writerow(row)
                    logf.flush()
                if cfg.max_steps and step - first_step >= cfg.max_steps:
                    stop = True
                if cfg.max_minutes:
                    stop = stop or time.time() - t0 > cfg.max_minutes * 60
                stop = stop or request.signal is not None
                if distributed:  # every rank stops at the same step (one alone would hang the others)
                    flag = torch.tensor([float(stop)], device=device)
                    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                    stop = bool(flag.item())
                if step >= total or stop:
                    break
            epoch += 1
        checkpoint()
    bar.close()
    if logf:
        logf.close()
        plot_curves(log_path, run_dir / "curves.png")
    if distributed:
        torch.distributed.barrier()
    if step < total:  # stopped early: not a finished branch (later stages must not use it yet)
        if rank == 0:
            why = request.signal or ("--max_minutes/--max_steps" if cfg.max_minutes or cfg.max_steps else
                                     "a signal to another process")
            print(f"{run_dir.name}: stopped at step {step}/{total} ({why}), saved; run the same command again "
                  "to resume", file=sys.stderr)
        raise SystemExit(EXIT_INCOMPLETE)
    return run_dir


@torch.no_grad()
def evaluate_branch(model: nn.Module, ds, space: BodySpace, device, batch: int = 128) -> float:
    """Mean vertex error (mm at 1.70 m) of a branch on a clean-mask dataset."""
    model.eval()
    sigma = torch.as_tensor(space.sigma)
    errs = []
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, num_workers=0)
    for mask, target in loader:
        pred = model(mask.to(device)).cpu()
        errs.append(mean_vertex_mm(pred, target, space, sigma))
    return float(torch.cat(errs).mean()) if errs else float("nan")


# ------------------------------------------------------- features and joint
@dataclass(frozen=True)
class FeatureConfig:
    data: str = "data/dataset"
    frontal_run: str = "runs/branch_frontal_cpu"
    lateral_run: str = "runs/branch_lateral_cpu"
    out: str = "runs/features/features.npz"
    perturbed_copies: int = 1  # extra perturbed descriptor copies of each training sample
    # the share of those copies' masks made through the evaluation's hand-drawn-like route (as train-branch's)
    hand_drawn_share: float = 0.0
    # also the frontal descriptor of each frontal mask mirrored left-right (``<split>_front_mirror``),
    # for a joint head with ``front_mirror``: the frontal branch at twice the batch
    mirror_front: bool = True
    # take the frontal columns (descriptors, mirrored ones, profiles, outlines) from this earlier features
    # file of the same bodies instead of running the frontal branch again, e.g. when only the lateral
    # branch changed (a new lateral layout): a third of the work. Its rows must be this run's rows, and
    # the settings it was made with (perturbed copies, hand-drawn share, limit, seed) this run's.
    reuse_front: str = ""
    # the same for the lateral columns, when only the frontal branch changed: two thirds of the work saved
    reuse_lateral: str = ""
    batch: int = 256
    threads: int = 2
    limit: int = 0
    seed: int = 0


def load_branch(run: Path, device="cpu", ck: dict | None = None) -> Branch:
    """A branch run's trained network, eval mode; ``ck``: its checkpoint (``branch_checkpoint``), loaded
    already."""
    if ck is None:
        ck = _load_checkpoint(run / "ckpt.pt", device)
    model = Branch(BranchArgs(**ck["args"]))
    model.load_state_dict(ck["model"])
    return model.eval().to(device, memory_format=torch.channels_last)


@torch.no_grad()
def _descriptors(model, ds, batch, device, mirror: bool = False):
    """(n, 512) fp16 descriptors of a one-view dataset, in its order; with ``mirror`` (frontal views),
    (n, 1024): each mask's and its mirror image's (``core.nets.front_descriptors``, as the Predictor).
    Also the inputs' (n, 384) fp16 coverage profiles (``core.nets.mask_profiles``) and (n, 1024) fp16
    outline readings (``core.nets.mask_outline``)."""
    out, profiles, outlines = [], [], []
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, num_workers=0)
    bf16 = device.type == "cpu" and fast_bf16_cpu()  # as the Predictor runs them on this CPU
    for mask, _ in tqdm(loader, desc="descriptors", leave=False):
        profiles.append(mask_profiles(mask).half())
        outlines.append(mask_outline(mask).half())
        x = mask.to(device, memory_format=torch.channels_last)
        d = front_descriptors(model, x, bf16) if mirror else model.descriptor(x, bf16)
        out.append(d.cpu().half())
    if not out:
        return (np.zeros((0, (2 if mirror else 1) * DESCRIPTOR), np.float16), np.zeros((0, PROFILE), np.float16),
                np.zeros((0, OUTLINE), np.float16))
    return torch.cat(out).numpy(), torch.cat(profiles).numpy(), torch.cat(outlines).numpy()


def _lateral_layout(ck: dict) -> str:
    """The lateral layout (``core.masks.LATERAL_LAYOUTS``) a lateral branch's or a joint head's checkpoint
    was made from; ``paper`` for those made before the option existed."""
    return str(ck.get("lateral_layout", "paper"))


#: the settings of an extract-features run that decide which masks of its bodies its rows hold (a reused file
#: must match them; its dataset may be another rendering of the same bodies, e.g. of another lateral layout:
#: the rows' targets and the layout check see to that)
_ROW_SETTINGS = ("perturbed_copies", "hand_drawn_share", "limit", "seed")


def _reused_features(path: str, option: str, cfg: "FeatureConfig"):
    """An earlier features file whose columns of one view a run takes (``--reuse_front``/``--reuse_lateral``),
    refused where the settings it was made with (kept in it since ``extract_config``; for older files, its
    folder's run record where that names the file) would give other masks than this run's."""
    file = REPO / path
    if not file.is_file():
        raise SystemExit(f"{option}: no features file {path}")
    data = load_npz(file, "features file", f"run extract-features again, or name another {option}")
    made = None
    if "extract_config" in data.files:
        made = json.loads(str(data["extract_config"]))
    elif (file.parent / "config.json").is_file():
        record = json.loads((file.parent / "config.json").read_text())
        if record.get("stage") == "extract-features" and (REPO / record["config"].get("out", "")) == file:
            made = record["config"]
    if made is not None:
        ours = asdict(cfg)
        differ = [k for k in _ROW_SETTINGS if k in made and made[k] != ours[k]]
        if differ:
            raise SystemExit(f"{option}: {path} was extracted with other settings ("
                             + ", ".join(f"{k} {made[k]!r}, this run {ours[k]!r}" for k in differ)
                             + "): its rows hold other masks")
    return data


def _features_key(cfg: "FeatureConfig", identity: dict) -> dict:
    """What a features file is made from: its settings (less the threads and batch, which change nothing), the
    dataset (its bodies and how their masks were rendered) and each branch's digest."""
    return {"config": {k: v for k, v in asdict(cfg).items() if k not in ("threads", "batch")},
            **_dataset_key(REPO / cfg.data), "branches": identity}


def _features_made_from(path: Path) -> dict | None:
    """The ``made_from`` record of a features file (None for one from before it was kept, or unreadable)."""
    if not zipfile.is_zipfile(path):  # (a file cut off: made again, or refused by the stage that reads it)
        return None
    try:
        with np.load(path) as f:
            return json.loads(str(f["made_from"])) if "made_from" in f.files else None
    except (OSError, ValueError, KeyError):
        return None


def run_features(cfg: FeatureConfig) -> Path:
    from training.dataset import MaskDataset, lateral_layout_of

    _single_process("extract-features")
    torch.set_num_threads(cfg.threads)
    device = _device()
    out = REPO / cfg.out
    _check_hand_drawn_share(cfg.hand_drawn_share)
    space = BodySpace.load()
    lateral_ck = branch_checkpoint(REPO / cfg.lateral_run, "lateral", "--lateral_run")
    _require_finished(lateral_ck, cfg.lateral_run, "--lateral_run")
    layout = _lateral_layout(lateral_ck)
    data_layout = lateral_layout_of(REPO / cfg.data)
    if layout != data_layout:
        raise SystemExit(f"{cfg.lateral_run} was trained on lateral masks of the {layout!r} layout, {cfg.data} "
                         f"holds the {data_layout!r} layout: extract with the lateral branch of this dataset")
    reused = {view: _reused_features(path, option, cfg)
              for view, path, option in (("front", cfg.reuse_front, "--reuse_front"),
                                         ("lateral", cfg.reuse_lateral, "--reuse_lateral")) if path}
    if len(reused) == 2:
        raise SystemExit("--reuse_front and --reuse_lateral together leave nothing to extract: name one of them")
    if "lateral" in reused and str(reused["lateral"]["lateral_layout"]) != layout:
        raise SystemExit(f"{cfg.reuse_lateral} holds lateral columns of the "
                         f"{str(reused['lateral']['lateral_layout'])!r} layout, {cfg.lateral_run} the {layout!r} one")
    if "front" in reused and cfg.mirror_front and "train_front_mirror" not in reused["front"].files:
        raise SystemExit(f"{cfg.reuse_front} has no mirrored frontal descriptors (--mirror_front=false, or extract "
                         "the frontal ones again)")
    front_ck = None  # (the branches whose columns are reused are not run)
    if "front" not in reused:
        front_ck = branch_checkpoint(REPO / cfg.frontal_run, "frontal", "--frontal_run")
        _require_finished(front_ck, cfg.frontal_run, "--frontal_run")
    identity = {}
    for view, ck in (("front", front_ck), ("lateral", lateral_ck)):
        if view in reused:
            old_id = reused[view][f"{view}_branch"] if f"{view}_branch" in reused[view].files else ""
            identity[view] = str(old_id)
        else:
            identity[view] = branch_identity(ck)
    made_from = _features_key(cfg, identity)
    if out.is_file() and _features_made_from(out) == made_from:
        print(f"extract-features: {cfg.out} holds these branches' descriptors of this dataset already, kept "
              "(delete it to extract them again)")
        return out
    write_run_record(out.parent, "extract-features", cfg)
    lateral = load_branch(REPO / cfg.lateral_run, device, lateral_ck) if "lateral" not in reused else None
    front = load_branch(REPO / cfg.frontal_run, device, front_ck) if front_ck is not None else None
    if device.type == "cpu" and fast_bf16_cpu():  # as the Predictor runs them on this CPU
        for branch in (front, lateral):
            if branch is not None:
                branch.to_bf16_trunk()
    columns = {"front": ("front", "front_profile", "front_outline") + (("front_mirror",) if cfg.mirror_front else ()),
               "lateral": ("lateral", "lateral_profile", "lateral_outline")}
    arrays = {"lateral_layout": np.array(layout), "extract_config": np.array(json.dumps(asdict(cfg))),
              "front_branch": np.array(identity["front"]), "lateral_branch": np.array(identity["lateral"]),
              "made_from": np.array(json.dumps(made_from))}
    for split, name in ((0, "train"), (1, "test"), (2, "realworld")):
        copies = [None] + ([cfg.seed + 7 + c for c in range(cfg.perturbed_copies)] if split == 0 else [])
        fs, ls, fp, lp, fo, lo, ws, bs = [], [], [], [], [], [], [], []
        for seed in copies:
            fds = MaskDataset(REPO / cfg.data, split, views=("front",), perturb=seed, sigma=space.sigma,
                              limit=cfg.limit, hand_drawn_share=cfg.hand_drawn_share)
            lds = MaskDataset(REPO / cfg.data, split, views=("lateral",), perturb=None if seed is None else seed + 1,
                              sigma=space.sigma, limit=cfg.limit, hand_drawn_share=cfg.hand_drawn_share)
            branches = []
            if "front" not in reused:
                branches.append((fs, fp, fo, front, fds, cfg.mirror_front))
            if "lateral" not in reused:
                branches.append((ls, lp, lo, lateral, lds, False))
            for descs, profiles, outlines, model, ds, mirror in branches:
                d, prof, outl = _descriptors(model, ds, cfg.batch, device, mirror=mirror)
                descs.append(d)
                profiles.append(prof)
                outlines.append(outl)
            ws.append((fds.coeffs[fds.index] / space.sigma).astype(np.float32))
            bs.append(fds.is_base)
        arrays[f"{name}_target"] = np.concatenate(ws)
        arrays[f"{name}_base"] = np.concatenate(bs)
        for view, old_file in reused.items():
            old = old_file[f"{name}_target"]
            if old.shape != arrays[f"{name}_target"].shape or not np.allclose(old, arrays[f"{name}_target"], atol=1e-5):
                raise SystemExit(f"{getattr(cfg, 'reuse_' + view)} does not hold this run's {name} rows (other "
                                 f"bodies, limit or perturbed copies): extract the {view} descriptors again")
            for k in columns[view]:
                arrays[f"{name}_{k}"] = old_file[f"{name}_{k}"]
        if "front" not in reused:
            front_all = np.concatenate(fs)
            arrays[f"{name}_front"] = front_all[:, :DESCRIPTOR]
            if cfg.mirror_front:
                arrays[f"{name}_front_mirror"] = front_all[:, DESCRIPTOR:]
            arrays[f"{name}_front_profile"] = np.concatenate(fp)
            arrays[f"{name}_front_outline"] = np.concatenate(fo)
        if "lateral" not in reused:
            arrays[f"{name}_lateral"] = np.concatenate(ls)
            arrays[f"{name}_lateral_profile"] = np.concatenate(lp)
            arrays[f"{name}_lateral_outline"] = np.concatenate(lo)
    tmp = out.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(out)
    return out


@dataclass(frozen=True)
class JointConfig:
    features: str = "runs/features/features.npz"
    run_dir: str = "runs/joint"
    # The head: ``linear`` (default since v10) is one fully connected layer fitted in closed form as the
    # ridge regression of the training rows (``ridge``: its penalty per training row, on standardized
    # inputs, so that it means the same for a dataset of any size); else the
    # paper's three layers, trained for ``epochs`` with the options below. Over the v7 branches'
    # descriptors and the profiles, the ridge took JointMaskNet on the real-world bodies to 7.34 mm against
    # the projections, against 8.06 for the three layers over the descriptors alone (the v9 head); the
    # three layers trained on what the ridge leaves did not lower the synthetic test error in 4 epochs
    # (7.093 mm each). MODEL_CARD.md, "The v10 joint head".
    linear: bool = True
    # With the outlines (v11), on the default dataset's 239,768 (weighted) rows, a penalty of 3000 against
    # 1 (the v10 head's) on the real-world bodies (probe against the projections): clean 7.225 -> 7.227 mm,
    # hand-drawn-like 13.04 -> 12.75, another rasterizer 7.88 -> 7.88; synthetic test 7.00 -> 6.99
    # (MODEL_CARD.md, "The v11 joint head").
    ridge: float = 0.0125
    # also read both masks' coverage profiles (``JointArgs.profiles``; features written by extract-features
    # since it writes them)
    profiles: bool = True
    # the profiles also hold both masks' outline readings (``JointArgs.outline``; features written by
    # extract-features since it writes them). Over the v7 branches, the ridge took JointMaskNet on the
    # real-world bodies from 7.34 to 7.23 mm against the projections (clean masks; MODEL_CARD.md).
    outline: bool = True
    # read the mirrored frontal mask's descriptor too (``JointArgs.front_mirror``; needs features
    # extracted with ``mirror_front``): the v9 head, over the v7 branches' descriptors, took JointMaskNet
    # on the real-world bodies from 8.48 to 8.31 mm (clean masks; MODEL_CARD.md)
    front_mirror: bool = True
    # with the ridge over the outlines: also fit FrontalNet's and LateralNet's readouts (``BranchArgs.readout``:
    # each view's descriptor(s) and profiles, the same columns of the same normal equations, at no extra
    # cost); ``export_weights`` writes them into the branches' files. Over the v7 branches, on the
    # real-world bodies against the projections: FrontalNet 10.30 -> 9.90 mm, LateralNet 18.67 -> 18.51
    # (clean masks; MODEL_CARD.md, "The v12 readouts").
    readouts: bool = True
    # with ``linear``: a small MLP (``JointArgs.residual``: two hidden layers this wide; 0 for none) over the
    # same standardized inputs, trained on what the ridge leaves for ``residual_epochs`` (the ridge fixed; the
    # squared vertex error; AdamW, cosine decay; the last epoch kept). Over the v14 features (the whole side
    # silhouette), on the real-world bodies, clean masks: 5.26 -> 4.61 mm in 12 epochs (probe; MODEL_CARD.md, "v15").
    residual: int = 512
    residual_epochs: int = 12
    residual_lr: float = 1e-3
    residual_dropout: float = 0.1
    oversample_base: int = 3  # each real (base) body's descriptors are seen (weighted) this many times
    epochs: int = 15  # the three layers: about 14,000 steps over the default dataset's descriptors
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lam_max: float = 0.8
    lam_ramp: float = 0.5
    dropout: float = 0.3  # 0.3 beat 0.1 on the real-world bodies (10.35 vs 10.82 mm from the same descriptors)
    threads: int = 2
    seed: int = 0


def _gram(x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, chunk: int = 16384):
    """The normal equations of least squares of ``y[rows]`` on ``x[rows]`` and a constant (its column last)
    -> (x'x (d+1, d+1), x'y (d+1, k)), accumulated in float64 over chunks of rows (a row listed twice weighs twice)."""
    d = x.shape[1]
    xtx = torch.zeros(d + 1, d + 1, dtype=torch.float64)
    xty = torch.zeros(d + 1, y.shape[1], dtype=torch.float64)
    for s in range(0, len(rows), chunk):
        idx = rows[s:s + chunk]
        xa = torch.cat([x[idx], torch.ones(len(idx), 1)], dim=1).double()
        xtx += xa.T @ xa
        xty += xa.T @ y[idx].double()
    return xtx, xty


def _solve_ridge(xtx: torch.Tensor, xty: torch.Tensor, lam: float, cols: torch.Tensor | None = None):
    """The ridge regression of :func:`_gram`'s equations over the columns ``cols`` of x (all by default)
    and the constant, penalty ``lam`` on the weights -> (weight (k, len(cols)), bias (k,))."""
    d = xtx.shape[0] - 1
    cols = torch.arange(d) if cols is None else cols
    keep = torch.cat([cols, torch.tensor([d])])
    a = xtx[keep][:, keep].clone()
    a[:len(cols), :len(cols)] += lam * torch.eye(len(cols), dtype=torch.float64)
    w = torch.linalg.solve(a, xty[keep])
    return w[:len(cols)].T.float().contiguous(), w[len(cols)].float()


def joint_inputs(f, split: str, args: JointArgs) -> tuple[torch.Tensor, ...]:
    """A features file's rows of a split (``train``, ``test``, ``realworld``) as a joint head with ``args``
    takes them (:meth:`JointMaskNet.inputs`' arguments, float32): the frontal descriptor(s), the lateral one
    and, with ``profiles``, both views' profiles (with ``outline``, and their outline readings)."""
    front = (f"{split}_front", f"{split}_front_mirror") if args.front_mirror else (f"{split}_front",)
    views = []
    if args.profiles:
        kinds = ("profile", "outline") if args.outline else ("profile",)
        views = [np.concatenate([f[f"{split}_{v}_{k}"] for k in kinds], axis=1) for v in ("front", "lateral")]
    return (torch.from_numpy(np.concatenate([f[k] for k in front], axis=1).astype(np.float32)),
            torch.from_numpy(f[f"{split}_lateral"].astype(np.float32)),
            *(torch.from_numpy(v.astype(np.float32)) for v in views))


def run_joint(cfg: JointConfig) -> Path:
    _single_process("train-joint")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir = REPO / cfg.run_dir
    space = BodySpace.load()
    sigma = torch.as_tensor(space.sigma)
    if not (REPO / cfg.features).is_file():
        raise SystemExit(f"--features {cfg.features}: no such file (run extract-features first)")
    f = load_npz(REPO / cfg.features, "features file", "run extract-features again")
    if cfg.front_mirror and "train_front_mirror" not in f.files:
        raise SystemExit(f"{cfg.features} has no mirrored frontal descriptors: run extract-features with "
                         "--mirror_front=true, or train-joint with --front_mirror=false")
    if cfg.profiles and "train_front_profile" not in f.files:
        raise SystemExit(f"{cfg.features} has no coverage profiles: run extract-features again (it writes them), "
                         "or train-joint with --profiles=false")
    if cfg.residual and not cfg.linear:
        raise SystemExit("train-joint --residual corrects the ridge head: use it with --linear=true, "
                         "or --residual=0 for the paper's three layers")
    args = JointArgs(dropout=cfg.residual_dropout if cfg.linear else cfg.dropout, front_mirror=cfg.front_mirror,
                     profiles=cfg.profiles, outline=cfg.outline and cfg.profiles, linear=cfg.linear,
                     residual=cfg.residual)
    if args.outline and "train_front_outline" not in f.files:  # (a head without profiles reads no outlines)
        raise SystemExit(f"{cfg.features} has no outline readings: run extract-features again (it writes them), "
                         "or train-joint with --outline=false")
    unused = (("epochs", "lr", "dropout", "lam_max", "lam_ramp") if cfg.linear else
              ("ridge", "readouts", "residual_epochs", "residual_lr", "residual_dropout"))
    unused = [k for k in unused if getattr(cfg, k) != getattr(JointConfig, k)]
    if unused:  # (accepted, and silently ignored before)
        print(f"train-joint: {', '.join('--' + k for k in unused)} {'is' if len(unused) == 1 else 'are'} for the "
              f"{'three trained layers (--linear=false)' if cfg.linear else 'ridge head (--linear=true)'}: ignored")
    _lock_run_dir(run_dir)  # (held until this process ends)
    # A fit cut off between two epochs goes on from the last one's checkpoint where it fits the same head to the
    # same features; the closed-form ridge before it is made again (the same, a few minutes).
    partial = run_dir / JOINT_PARTIAL
    fit_key = {"config": {k: v for k, v in asdict(cfg).items() if k not in ("run_dir", "threads")},
               "features": _features_made_from(REPO / cfg.features) or _file_key(REPO / cfg.features),
               "body_space_sha256": sha256_of(REPO / "resources" / "body_space.npz")}
    if _same_key(_saved_key(run_dir / "ckpt.pt", "fit_key"), fit_key):  # (as extract-features keeps its file)
        print(f"train-joint: {cfg.run_dir} holds a head fitted with these settings to these features already, kept "
              "(delete its ckpt.pt to fit it again)")
        return run_dir
    # (after the checks: a run refused leaves the last record; a fit resumed keeps the commit it began at)
    write_run_record(run_dir, "train-joint", cfg, resumed=_same_key(_saved_key(partial, "key"), fit_key))

    x, vx = joint_inputs(f, "train", args), joint_inputs(f, "test", args)
    y, vy = (torch.from_numpy(f[f"{s}_target"].astype(np.float32)) for s in ("train", "test"))
    is_base = f["train_base"] if "train_base" in f.files else np.zeros(len(y), bool)
    rows = torch.from_numpy(oversampled(is_base, cfg.oversample_base))
    model = JointMaskNet(args)
    z = None  # the training rows' standardized inputs, as model.inputs gives them: what the ridge and the MLP read
    if args.profiles:  # standardize every input by the training rows' mean and spread
        z = torch.cat(x, dim=1)
        model.in_shift.copy_(z.mean(0))
        model.in_scale.copy_(z.std(0).clamp_min(1e-3))
        if cfg.linear:  # (in place: the 229k x 4352 rows are not joined a second time; as model.inputs does)
            z.sub_(model.in_shift).div_(model.in_scale).clamp_(-STANDARDIZED_CLIP, STANDARDIZED_CLIP)
        else:
            z = None

    # the residual MLP's epochs are scored on a seeded sample of the synthetic test split (its log and
    # curves); the head kept, on the whole split
    sample = torch.from_numpy(np.sort(np.random.default_rng(cfg.seed).choice(len(vy), min(2000, len(vy)), replace=False)))

    def validate(rows: torch.Tensor | None = None) -> float:
        model.eval()
        rows = torch.arange(len(vy)) if rows is None else rows
        if not len(rows):
            return float("nan")
        with torch.no_grad():  # (in chunks: a chunk's vertices are 4096 x N x 3 floats)
            err = [mean_vertex_mm(model(*(t[r] for t in vx)), vy[r], space, sigma) for r in rows.split(4096)]
        return float(torch.cat(err).mean())

    log_path = run_dir / "log.csv"
    readouts = {}
    if cfg.linear:
        with torch.no_grad():
            z = model.inputs(*x) if z is None else z
            del x
            xtx, xty = _gram(z, y, rows)
            w, b = _solve_ridge(xtx, xty, cfg.ridge * len(rows))
            model.fc.weight.copy_(w)
            model.fc.bias.copy_(b)
            if cfg.readouts and args.outline:
                readouts = _fit_readouts(model, xtx, xty, cfg.ridge * len(rows), vx, vy, space, sigma)
            del xtx, xty
        val = validate()
        print(f"joint head, ridge: synthetic test mean vertex error {val:.2f} mm")
        with open(log_path, "w", newline="") as logf:
            writer = csv.DictWriter(logf, ["step", "train_loss", "val_mm"])
            writer.writeheader()
            writer.writerow({"step": 0, "train_loss": "", "val_mm": f"{validate(sample) if args.residual else val:.3f}"})
            if args.residual:
                _train_residual(model, cfg, z, y, rows, sigma ** 2, lambda: validate(sample), writer, logf,
                                (partial, fit_key))
                val = validate()
        if args.residual:
            plot_curves(log_path, run_dir / "curves.png")
    else:
        val = _train_layers(model, cfg, x, y, rows, sigma ** 2, validate, log_path, (partial, fit_key))
        plot_curves(log_path, run_dir / "curves.png")
    layout = str(f["lateral_layout"]) if "lateral_layout" in f.files else "paper"
    branches = {name: str(f[f"{view}_branch"]) for name, view in (("frontal", "front"), ("lateral", "lateral"))
                if f"{view}_branch" in f.files and str(f[f"{view}_branch"])}  # (which branches made its inputs)
    save_atomic({"model": model.state_dict(), "args": asdict(model.args), "config": asdict(cfg), "fit_key": fit_key,
                 "commit": git_commit(), "val_mm": val, "lateral_layout": layout, **({"readouts": readouts} if readouts else {}),
                 **({"branches": branches} if branches else {})}, run_dir / "ckpt.pt")
    partial.unlink(missing_ok=True)
    kind = ("ridge and residual MLP, last epoch" if args.residual else "ridge") if cfg.linear else "three layers, last epoch"
    print(f"joint head ({kind}): synthetic test mean vertex error {val:.2f} mm")
    return run_dir


def _fit_readouts(model: JointMaskNet, xtx: torch.Tensor, xty: torch.Tensor, lam: float, vx: tuple,
                  vy: torch.Tensor, space: BodySpace, sigma: torch.Tensor) -> dict:
    """FrontalNet's and LateralNet's readouts (``BranchArgs.readout``) from the joint ridge's normal
    equations: each over its view's columns (the frontal descriptor(s) or the lateral one, and the view's
    profiles with the outlines), standardized as the joint head's inputs -> {view: readout} as
    :func:`export_weights` writes it into the branch's file."""
    a = model.args
    fw, pw = a.front_width, a.profile_width
    lat0, fp0 = fw, fw + a.descriptor
    cols = {"frontal": torch.cat([torch.arange(fw), torch.arange(fp0, fp0 + pw)]),
            "lateral": torch.cat([torch.arange(lat0, lat0 + a.descriptor), torch.arange(fp0 + pw, fp0 + 2 * pw)])}
    z = model.inputs(*vx)
    out = {}
    for view, c in cols.items():
        w, b = _solve_ridge(xtx, xty, lam, c)
        val = float(mean_vertex_mm(z[:, c] @ w.T + b, vy, space, sigma).mean()) if len(vy) else float("nan")
        print(f"{view} readout (ridge): synthetic test mean vertex error {val:.2f} mm")
        out[view] = {"weight": w, "bias": b, "shift": model.in_shift[c].clone(), "scale": model.in_scale[c].clone(),
                     "mirror": view == "frontal" and a.front_mirror, "val_mm": val}
    return out


def _train_residual(model: JointMaskNet, cfg: JointConfig, z: torch.Tensor, y: torch.Tensor, rows: torch.Tensor,
                    sigma2: torch.Tensor, validate: Callable[[], float], writer: csv.DictWriter, logf,
                    resume: tuple[Path, dict] | None = None) -> float:
    """The residual MLP (``JointArgs.residual``) trained on what the fitted ridge (``model.fc``, fixed)
    leaves of the training rows ``rows`` of the standardized inputs ``z``: the squared vertex error
    (the whitened difference weighted by the body space's variances ``sigma2``), AdamW with cosine decay
    to 5 %, ``residual_epochs`` epochs, the last one kept. ``validate`` scores each epoch for the log; ``resume``
    as :func:`_fit_epochs` takes it -> the last one's figure."""
    with torch.no_grad():
        base = torch.cat([model.fc(z[s:s + 65536]) for s in range(0, len(z), 65536)])

    def loss_of(idx: torch.Tensor, step: int, total: int) -> torch.Tensor:
        d = base[idx] + model.res(z[idx]) - y[idx]
        return (d ** 2 * sigma2).sum(1).mean() / sigma2.sum()

    return _fit_epochs(model, model.res.parameters(), cfg, rows, cfg.residual_epochs, cfg.residual_lr, 0, loss_of,
                       validate, writer, logf, "joint residual", resume)


def _train_layers(model: JointMaskNet, cfg: JointConfig, x: tuple, y: torch.Tensor, rows: torch.Tensor,
                  sigma2: torch.Tensor, validate: Callable[[], float], log_path: Path,
                  resume: tuple[Path, dict] | None = None) -> float:
    """The paper's three layers trained on the descriptors (AdamW, cosine schedule, the shape loss over
    the body space's ``sigma2``); the last epoch's head is kept -> its synthetic test error."""
    # The head kept is the last epoch's (the cosine schedule's end). The synthetic test split's
    # error is logged per epoch for the curves only: choosing the epoch by it (as until v7, where
    # the best epoch was the last anyway) would make the evaluation's synthetic figures optimistic.
    def loss_of(idx: torch.Tensor, step: int, total: int) -> torch.Tensor:
        return shape_loss(model(*(t[idx] for t in x)), y[idx], sigma2, lam_at(step, total, cfg.lam_max, cfg.lam_ramp))

    with open(log_path, "w", newline="") as logf:
        writer = csv.DictWriter(logf, ["step", "train_loss", "val_mm"])
        writer.writeheader()
        return _fit_epochs(model, model.parameters(), cfg, rows, cfg.epochs, cfg.lr, 100, loss_of, validate,
                           writer, logf, "joint", resume)


def _fit_epochs(model: nn.Module, params, cfg: JointConfig, rows: torch.Tensor, epochs: int, lr: float, warmup: int,
                loss_of: Callable[[torch.Tensor, int, int], torch.Tensor], validate: Callable[[], float],
                writer: csv.DictWriter, logf, desc: str, resume: tuple[Path, dict] | None = None) -> float:
    """AdamW over ``params`` for ``epochs`` passes over the (weighted) training ``rows``, shuffled, in
    batches of ``cfg.batch``; the learning rate warmed up over ``warmup`` steps, then cosine decay to 5 %.
    ``loss_of(rows of the batch, step, total steps)`` is the batch's loss. Each epoch is validated and
    logged -> the last epoch's figure.

    ``resume`` = (path, key): after each epoch the fit so far (the model, the optimizer, the random states, the
    log's rows) is saved there with ``key``; a fit started again with the same key goes on after the last epoch
    saved, to the same head as one not cut off. One saved with another key is set aside."""
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=cfg.weight_decay)
    n = len(rows)
    steps_per_epoch = max(1, n // cfg.batch)
    total = epochs * steps_per_epoch
    g = torch.Generator().manual_seed(cfg.seed)
    val, step, start, logged = float("nan"), 0, 0, []
    if resume is not None and resume[0].is_file():
        ck = _load_checkpoint(resume[0], keys=("model", "epoch", "key"))
        if not _same_key(ck["key"], resume[1]):
            print(f"{desc}: {resume[0]} is a fit of other settings or features: starting over")
        elif ck["epoch"] <= epochs:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            g.set_state(ck["generator"])
            torch.set_rng_state(ck["torch_rng"])
            start, step, val, logged = ck["epoch"], ck["step"], ck["val"], list(ck["log"])
            writer.writerows(logged)
            print(f"{desc}: resumed after epoch {start} of {epochs} ({resume[0]})")
    # A Ctrl-C or SIGTERM stops the fit at the step under way: the epochs saved before it are what a run started
    # again resumes from (an epoch is a few seconds to a minute: it is not saved part-way).
    with StopRequest() as request:
        for epoch in tqdm(range(start, epochs), desc=desc, initial=start, total=epochs):
            model.train()
            perm = rows[torch.randperm(n, generator=g)]
            tot = 0.0
            for b in range(steps_per_epoch):
                idx = perm[b * cfg.batch:(b + 1) * cfg.batch]
                for pg in opt.param_groups:
                    pg["lr"] = lr_at(step, total, lr, warmup)
                loss = loss_of(idx, step, total)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                tot += loss.item()
                if request.signal:
                    break
            if request.signal:
                saved = (f"the {epoch} epoch{'s' if epoch > 1 else ''} before it saved ({resume[0]}): run the same "
                         "command again to resume" if resume is not None and epoch else
                         "no epoch was saved yet: run the same command again")
                print(f"{desc}: stopped in epoch {epoch + 1} of {epochs} ({request.signal}); {saved}",
                      file=sys.stderr)
                raise SystemExit(EXIT_INCOMPLETE)
            val = validate()
            logged.append({"step": step, "train_loss": f"{tot / steps_per_epoch:.5f}", "val_mm": f"{val:.3f}"})
            writer.writerow(logged[-1])
            logf.flush()
            if resume is not None:
                save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "generator": g.get_state(),
                             "torch_rng": torch.get_rng_state(), "epoch": epoch + 1, "step": step, "val": val,
                             "log": logged, "key": resume[1]}, resume[0])
    return val


def _same_key(a, b) -> bool:
    """Whether two keys (fit keys, as saved and as made now) are the same, tuples and lists alike."""
    return a is not None and json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def _saved_key(path: Path, name: str):
    """The key ``name`` that a joint head's ``ckpt.pt`` or partial fit was saved with; None where the file is not
    there, cannot be read (it is made again) or has none (one saved before keys were kept)."""
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 (cut off, another format: torch raises several kinds)
        return None
    return ck.get(name) if isinstance(ck, dict) else None


def _file_key(path: Path) -> dict:
    """A file, as far as its name, size and time tell it (for one too large to hash each run)."""
    st = path.stat()
    return {"path": str(path), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


# ------------------------------------------------------------ shipping
def export_weights(frontal_run: Path, lateral_run: Path, joint_run: Path, out_dir: Path, preset: str,
                   extra: dict | None = None) -> None:
    """Write ``frontal.pt``, ``lateral.pt``, ``joint.pt`` (plain tensors and primitives only); the branches'
    files also hold the readouts fitted with the joint head (``JointConfig.readouts``), where it has them."""
    out_dir.mkdir(parents=True, exist_ok=True)
    bs_sha = sha256_of(REPO / "resources" / "body_space.npz")
    if not (joint_run / "ckpt.pt").is_file():
        raise SystemExit(f"{joint_run}: no ckpt.pt (not a train-joint run, or not finished)")
    joint = _load_checkpoint(joint_run / "ckpt.pt", keys=("model", "args"))
    runs = {"frontal": frontal_run, "lateral": lateral_run}
    cks = {name: branch_checkpoint(run, name, f"--{name}_run") for name, run in runs.items()}
    layout = _lateral_layout(cks["lateral"])
    if _lateral_layout(joint) != layout:  # (checked before any file is written)
        raise SystemExit(f"{joint_run} read lateral masks of the {_lateral_layout(joint)!r} layout, {lateral_run} "
                         f"was trained on the {layout!r} layout: train the joint head on this branch's features")
    for name, made_by in joint.get("branches", {}).items():  # (joint heads from before it was recorded: unchecked)
        if branch_identity(cks[name]) != made_by:
            raise SystemExit(f"{joint_run} was fitted on the descriptors of another {name} branch than {runs[name]}: "
                             "extract its features and fit the joint head again with this branch")
    for name, run in runs.items():  # (every check before the first file is written: no mixed set is left)
        ck = cks[name]
        if ck.get("total") is not None and ck["step"] < ck["total"]:
            raise SystemExit(f"{run} stopped at step {ck['step']} of {ck['total']}: finish its training "
                             "(run train-branch again) before exporting it")
    trained = {str(ck["config"].get("preset")) for ck in cks.values() if (ck.get("config") or {}).get("preset")}
    if len(trained) > 1:
        raise SystemExit(f"the branches were trained with different presets ({', '.join(sorted(trained))}): ship two "
                         "branches of one preset")
    if not preset and len(trained) == 1:
        preset = trained.pop()
    elif trained and trained != {preset}:
        raise SystemExit(f"the branches were trained with the {', '.join(sorted(trained))} preset, not {preset!r}: "
                         f"pass --preset={sorted(trained)[0]}")
    preset = preset or "cpu"
    common = {"format": WEIGHTS_FORMAT, "body_space_sha256": bs_sha, "commit": git_commit(), "preset": preset,
              "lateral_layout": layout}
    for name, run in runs.items():
        ck = cks[name]
        args, state = dict(ck["args"]), dict(ck["model"])
        readout = joint.get("readouts", {}).get(name)
        if readout is not None:  # the readout fitted with the joint head (run_joint): into the branch's own file
            args.update(readout=True, readout_mirror=bool(readout["mirror"]))
            state.update({"readout.weight": readout["weight"], "readout.bias": readout["bias"],
                          "readout_shift": readout["shift"], "readout_scale": readout["scale"]})
        save_atomic({**common, "kind": "branch", "view": name, "args": args, "state_dict": state,
                     "config": ck["config"], "step": ck["step"],
                     **({"readout_config": joint["config"]} if readout is not None else {})}, out_dir / f"{name}.pt")
    ck = joint
    save_atomic({**common, "kind": "joint", "args": ck["args"], "state_dict": ck["model"], "config": ck["config"]},
                out_dir / "joint.pt")
