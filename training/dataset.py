"""Stage ``render``: masks, coefficients and joints of every body, in shards; and the torch Dataset.

``python -m training render`` reads ``data/augment/bodies.npz`` and writes
``data/dataset/``:

- ``meta.npz``: ``coeffs (M, 50) float32``, ``scheme (M,) int8`` + ``scheme_names``,
  ``split (M,) int8`` (0 train, 1 test, 2 realworld), ``joints (M, J, 3) float16``
  (normalized frame, from the joint regressor; for real-world bodies, anny's own
  rig joints), ``shard (M,) int32``, ``row (M,) int32``;
- ``masks_NNN.npy``: ``(n, 2, STORE_PX * STORE_PX / 8) uint8``, the framed
  front and lateral masks at ``STORE_PX`` (256) px, bit-packed; memory-mapped
  by the DataLoader, never loaded whole;
- ``manifest.json``: counts per scheme and split, timings, config.

Real-world bodies are rendered from their exact anny vertices, everything else
from its body-space coefficients plus *detail*: what the 50 components leave out
of a real body (``data/space/detail.npz``, exact minus projected vertices of the
PCA's own bodies; see ``training.space.DETAIL_FILE``). A base body gets its own;
every other body the detail of a base body of the training split drawn at random
(seeded). Without it, every training mask is the silhouette of a smooth PCA body,
and the real-world bodies' masks, made from exact meshes, are unlike all of them:
the shipped v3 nets lost 1.3 mm to that. ``--detail=`` renders without it; by default
(``auto``) the bank beside the population file is used when it is there.
Rendering uses ``core.masks`` (the app's renderer and framing) over both cores
(the kernel releases the GIL).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shapemask_studio.core.body_space import BodySpace
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.masks import MaskRenderer, frame_mask
from training.config import REPO, repo_relative, write_run_record
from training.inputs import load_npz, shard_shape
from training.space import detail_bank

STORE_PX = 256  #: stored masks are framed at twice the network's resolution


@dataclass(frozen=True)
class RenderConfig:
    bodies: str = "data/augment/bodies.npz"
    population: str = "data/space/population.npz"
    out_dir: str = "data/dataset"
    render_rows: int = 480  # rows the body spans when rendered, before framing to STORE_PX
    shard_size: int = 4096
    threads: int = 2
    limit: int = 0  # render only the first N bodies (tests); 0 = all
    # The detail bank added to every body-space body: "auto" = detail.npz beside the population file
    # if it is there (else none, with a notice); a path (it must exist); "" = none.
    detail: str = "auto"
    detail_seed: int = 0
    # what the lateral masks show (``core.masks.LATERAL_LAYOUTS``): ``whole`` (the whole side silhouette,
    # the arms included: what ships since v14) or ``paper`` (DESIGN.md and the paper: the arms and the right
    # leg removed). With the v7 data, the whole layout took JointMaskNet from 7.52 to 5.26 mm (MODEL_CARD.md, v14).
    lateral_layout: str = "whole"


def shard_shape_of(rows: int) -> tuple[int, int, int]:
    """The shape of a ``masks_NNN.npy`` shard of ``rows`` bodies (each a front and a lateral bit-packed mask)."""
    return (rows, 2, STORE_PX * STORE_PX // 8)


def pack(mask: np.ndarray) -> np.ndarray:
    return np.packbits(mask.ravel())


def unpack(bits: np.ndarray, px: int = STORE_PX) -> np.ndarray:
    return np.unpackbits(np.asarray(bits), count=px * px).reshape(px, px).astype(bool)


def _render_one(renderer: MaskRenderer, vertices: np.ndarray, rows: int) -> np.ndarray:
    front, lateral = renderer.render(vertices, rows)
    return np.stack([pack(frame_mask(front, STORE_PX) >= 0.5), pack(frame_mask(lateral, STORE_PX) >= 0.5)])


class _Detail:
    """Which detail (``training.space.DETAIL_FILE``) each body gets: a base body its own, any other body
    (not real-world) that of a random base body of the training split."""

    def __init__(self, path: Path, bodies, scheme: np.ndarray, split: np.ndarray, seed: int):
        if not path.exists():
            raise SystemExit(f"{path} is missing: make it with `python -m training space --detail_only=true` "
                             "(needs anny), or render without detail with --detail=")
        bank = load_npz(path, "detail bank", "make it again with `python -m training space --detail_only=true`")
        self.path, self.seed = path, seed
        self.residual = bank["residual"]
        bank_rows = {int(r): i for i, r in enumerate(bank["index"])}
        names = [str(x) for x in bodies["scheme_names"]]
        base_index = np.asarray(bodies["base_index"])[: len(scheme)]
        base = scheme == names.index("base")
        missing = [int(r) for r in base_index[base] if int(r) not in bank_rows]
        if missing:
            raise SystemExit(f"{path} has no detail for {len(missing)} base bodies (e.g. population row {missing[0]})")
        self.own = np.full(len(scheme), -1, np.int64)
        self.own[base] = [bank_rows[int(r)] for r in base_index[base]]
        self.pool = self.own[base & (split == 0)]  # random detail comes from training bodies only
        if len(self.pool) == 0 and np.any(~base & (split != 2)):
            raise SystemExit("no base body in the training split to take detail from; render with --detail=")
        self.realworld = split == 2

    def for_rows(self, idx: np.ndarray, shard: int) -> np.ndarray:
        """(len(idx), N, 3) float32 detail to add to the bodies ``idx`` (zero for real-world bodies)."""
        rng = np.random.default_rng([self.seed, shard])
        pick = np.where(self.own[idx] >= 0, self.own[idx], self.pool[rng.integers(0, len(self.pool), len(idx))])
        out = self.residual[pick].astype(np.float32)
        out[self.realworld[idx]] = 0.0
        return out

    def describe(self) -> dict:
        return {"file": repo_relative(self.path),
                "bank_bodies": int(len(self.residual)), "random_pool": int(len(self.pool)), "seed": self.seed}


RENDER_KEY = "render_key.json"  #: what the shards of a dataset folder were rendered from (resuming checks it)


def _render_key(cfg: RenderConfig, detail_path: Path | None) -> dict:
    """What decides the shards' content: the input files (by sha256) and the settings that shape a mask."""
    from shapemask_studio.core.resources import resource_path, sha256_of

    return {"bodies_sha256": sha256_of(REPO / cfg.bodies), "population_sha256": sha256_of(REPO / cfg.population),
            "detail_sha256": sha256_of(detail_path) if detail_path is not None else None,
            "body_space_sha256": sha256_of(resource_path("body_space.npz")),
            "render_rows": cfg.render_rows, "shard_size": cfg.shard_size, "limit": cfg.limit,
            "detail_seed": cfg.detail_seed, "store_px": STORE_PX,
            **({"lateral_layout": cfg.lateral_layout} if cfg.lateral_layout != "paper" else {})}


def _claim_out_dir(out: Path, key: dict) -> None:
    """Keep the finished shards of an earlier call (resume) only if they were rendered from the same inputs."""
    path = out / RENDER_KEY
    out.mkdir(parents=True, exist_ok=True)
    shards = sorted(out.glob("masks_[0-9][0-9][0-9].npy"))
    if shards:
        old = json.loads(path.read_text()) if path.exists() else None
        if old != key:
            what = ("was rendered by an older version, which recorded no inputs" if old is None else
                    "was rendered from other inputs: " + ", ".join(k for k in key if old.get(k) != key[k]))
            raise SystemExit(f"{out} holds {len(shards)} shards that would be resumed, but it {what}. "
                             "Delete the folder, or pass another --out_dir")
    path.write_text(json.dumps(key, indent=2))


def run(cfg: RenderConfig) -> dict:
    out = REPO / cfg.out_dir
    space = BodySpace.load()
    bodies = load_npz(REPO / cfg.bodies, "bodies file", "run augment again")
    coeffs = bodies["coeffs"].astype(np.float32)
    scheme, split = bodies["scheme"], bodies["split"]
    m = len(coeffs) if not cfg.limit else min(cfg.limit, len(coeffs))
    coeffs, scheme, split = coeffs[:m], scheme[:m], split[:m]
    pop = load_npz(REPO / cfg.population, "population file", "run space again")
    rw_rows = np.flatnonzero(split == 2)
    rw_vertices = pop["realworld_vertices"]
    if len(rw_rows) > len(rw_vertices):
        raise RuntimeError("more real-world bodies than population.npz holds")
    joints = space.joints(coeffs).astype(np.float16)
    if len(rw_rows):
        pop_joints = pop["joints"][pop["realworld_index"]]
        joints[rw_rows] = pop_joints[: len(rw_rows)].astype(np.float16)

    detail_path = detail_bank(cfg.population, cfg.detail)
    detail = None
    if cfg.detail and (cfg.detail != "auto" or detail_path.exists()):
        detail = _Detail(detail_path, bodies, scheme, split, cfg.detail_seed)
    else:
        print(f"rendering the body-space bodies without detail ({detail_path} is not there)" if cfg.detail
              else "rendering the body-space bodies without detail (--detail is empty)")

    _claim_out_dir(out, _render_key(cfg, detail_path if detail is not None else None))
    write_run_record(out, "render", cfg)  # (after the checks: a run refused leaves the last record)
    renderer = MaskRenderer(space.faces, space.parts, lateral_layout=cfg.lateral_layout)
    renderer.render(space.mean, cfg.render_rows)  # compile the kernel once, before the threads
    n_shards = (m + cfg.shard_size - 1) // cfg.shard_size
    t0 = time.time()
    rendered = 0
    with ThreadPoolExecutor(cfg.threads) as pool:
        for s in tqdm(range(n_shards), desc="shards"):
            path = out / f"masks_{s:03d}.npy"
            idx = np.arange(s * cfg.shard_size, min(m, (s + 1) * cfg.shard_size))
            if path.exists():  # resumable: finished shards are kept, a cut-off one (a copy stopped) made again
                found = shard_shape(path)
                if found == shard_shape_of(len(idx)):
                    continue
                tqdm.write(f"render: {path.name} is " + ("cut off or not a shard" if found is None else
                                                         f"of shape {found}, not {shard_shape_of(len(idx))}")
                           + ": rendering it again")
            verts = space.to_vertices(coeffs[idx])
            if detail is not None:
                verts += detail.for_rows(idx, s)
            rw = np.isin(idx, rw_rows)
            if rw.any():
                verts[rw] = rw_vertices[np.searchsorted(rw_rows, idx[rw])]
            shard = np.stack(list(pool.map(lambda v: _render_one(renderer, v, cfg.render_rows), verts)))
            tmp = out / f"masks_{s:03d}.tmp.npy"
            np.save(tmp, shard)
            tmp.replace(path)
            rendered += len(idx)
    elapsed = time.time() - t0
    names = [str(x) for x in bodies["scheme_names"]]
    np.savez(
        out / "meta.npz", coeffs=coeffs, scheme=scheme, scheme_names=bodies["scheme_names"], split=split,
        joints=joints, shard=(np.arange(m) // cfg.shard_size).astype(np.int32),
        row=(np.arange(m) % cfg.shard_size).astype(np.int32),
    )
    manifest = {
        "bodies": int(m),
        "per_scheme": {n: int((scheme == i).sum()) for i, n in enumerate(names)},
        "per_split": {k: int((split == i).sum()) for i, k in enumerate(("train", "test", "realworld"))},
        "store_px": STORE_PX,
        "render_rows": cfg.render_rows,
        "lateral_layout": cfg.lateral_layout,
        "detail": detail.describe() if detail is not None else None,
        "rendered_now": rendered,
        "seconds": round(elapsed, 1),
        "pairs_per_s": round(rendered / elapsed, 1) if rendered else None,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(json.dumps(manifest, indent=2))
    return manifest


def lateral_layout_of(root: str | Path) -> str:
    """What the lateral masks of a rendered dataset show (``core.masks.LATERAL_LAYOUTS``): its manifest's
    ``lateral_layout``; ``paper`` for a dataset rendered before the option existed."""
    path = Path(root) / "manifest.json"
    return json.loads(path.read_text()).get("lateral_layout", "paper") if path.exists() else "paper"


def oversampled(is_base: np.ndarray, factor: int) -> np.ndarray:
    """Rows that list every row once and each base (real) row ``factor`` times in all.

    Parameters
    ----------
    is_base : (M,) bool
    factor : int, >= 1

    Returns
    -------
    (M + (factor - 1) * is_base.sum(),) int64: ``0..M-1``, then the base rows' extra copies.
    """
    is_base = np.asarray(is_base, bool)
    extra = np.repeat(np.flatnonzero(is_base), max(int(factor), 1) - 1)
    return np.concatenate([np.arange(len(is_base)), extra])


class MaskDataset:
    """Memory-mapped dataset of one split: items are (front, lateral, whitened coeffs).

    Parameters
    ----------
    root : the render stage's output folder
    split : 0 train, 1 test, 2 realworld
    views : which masks to return ("front", "lateral" or both)
    perturb : perturb masks (training) with this seed base; None = clean masks
    hand_drawn_share : with ``perturb``, the share of masks made through the evaluation's hand-drawn-like
        route (``training.perturb.HAND_DRAWN``) instead of the training perturbations
    oversample_base : list each base (real, PCA-building) body this many times
    """

    def __init__(self, root: str | Path, split: int, views=("front", "lateral"), perturb: int | None = None,
                 sigma: np.ndarray | None = None, limit: int = 0, oversample_base: int = 1,
                 hand_drawn_share: float = 0.0):
        from training.perturb import PerturbConfig

        self.root = Path(root)
        meta = load_npz(self.root / "meta.npz", "dataset meta file", "run render again")
        self.index = np.flatnonzero(meta["split"] == split)
        if limit:
            self.index = self.index[:limit]
        names = [str(n) for n in meta["scheme_names"]]
        self.is_base = (meta["scheme"][self.index] == names.index("base") if "base" in names
                        else np.zeros(len(self.index), bool))
        rows = oversampled(self.is_base, oversample_base)
        self.index, self.is_base = self.index[rows], self.is_base[rows]
        self.coeffs = meta["coeffs"]
        self.scheme, self.scheme_names = meta["scheme"], names
        self.shard = meta["shard"]
        self.row = meta["row"]
        self.views = tuple(views)
        self.lateral_layout = lateral_layout_of(self.root)
        self.perturb = perturb
        self.sigma = sigma if sigma is not None else BodySpace.load().sigma
        self.pcfg = PerturbConfig()
        self.hand_drawn_share = float(hand_drawn_share)
        self._check_shards()
        self._shards: dict[int, np.ndarray] = {}
        self._rng = None
        self.epoch = 0

    def _check_shards(self) -> None:
        """Refuse a shard this split reads that is cut off or holds other rows than meta.npz lists (here, in the
        process that builds the dataset: in a loader's worker it would fail mid-epoch, wrapped in its traceback)."""
        for s in np.unique(self.shard[self.index]):
            path = self.root / f"masks_{int(s):03d}.npy"
            want = shard_shape_of(int(np.count_nonzero(self.shard == s)))
            found = shard_shape(path) if path.exists() else None
            if found != want:
                what = ("missing" if not path.exists() else "cut off or not a shard" if found is None else
                        f"of shape {found}, not {want} as meta.npz lists it")
                raise ShapeMaskError(f"{path} is {what}: run render again on {self.root} (it renders such a "
                                     "shard anew)")

    def set_epoch(self, epoch: int) -> None:
        """Perturb the next epoch's masks from a stream that depends on (seed, epoch, worker) only."""
        if int(epoch) != self.epoch:
            self.epoch, self._rng = int(epoch), None

    def __len__(self) -> int:
        return len(self.index)

    def take(self, items: np.ndarray) -> "MaskDataset":
        """Keep only these items (e.g. a seeded random sample of the split); returns self."""
        items = np.asarray(items, np.int64)
        self.index, self.is_base = self.index[items], self.is_base[items]
        return self

    def _bits(self, i: int) -> np.ndarray:
        s = int(self.shard[i])
        if s not in self._shards:
            self._shards[s] = np.load(self.root / f"masks_{s:03d}.npy", mmap_mode="r")
        return self._shards[s][int(self.row[i])]

    def mask(self, item: int, view: str) -> np.ndarray:
        """Stored (256, 256) bool mask of item ``item``."""
        return unpack(self._bits(int(self.index[item]))[0 if view == "front" else 1])

    def __getitem__(self, item: int):
        import torch

        from training.perturb import HAND_DRAWN, make_input

        i = int(self.index[item])
        bits = self._bits(i)
        rng = None
        if self.perturb is not None:
            if self._rng is None:
                import torch.utils.data as tud

                info = tud.get_worker_info()
                self._rng = np.random.default_rng([self.perturb, info.id if info else 0, self.epoch])
            rng = self._rng
        # (no draw when the share is 0: the shipped branches' perturbation streams stay as they were)
        pcfg = HAND_DRAWN if rng is not None and self.hand_drawn_share and rng.random() < self.hand_drawn_share \
            else self.pcfg
        out = []
        for v in self.views:
            m = unpack(bits[0 if v == "front" else 1])
            out.append(torch.from_numpy(make_input(m, v, rng, pcfg))[None])
        target = torch.from_numpy(self.coeffs[i] / self.sigma)
        return (*out, target)
