"""FrontalNet, LateralNet and JointMaskNet (paper: "Network architecture", "Implementation details").

Each branch: an 11x11 then a 7x7 convolution, three dense blocks of three
BN-ReLU-Conv5x5 (pad 2) layers with growth rate 12, each followed by a
transition (BN-ReLU-Conv1x1 + 2x2 max-pool), then three fully connected layers,
the last 512 wide: that 512-d vector is the branch's *descriptor*. FrontalNet
and LateralNet end in their own 50-output layer; JointMaskNet concatenates the
two descriptors (1024) into three fully connected layers -> 50 coefficients.
ReLU everywhere but the last layer. The branches share no parameters.

Beyond the paper, the frontal view is also read mirrored (:func:`front_descriptors`):
a frontal mask flipped left-right is the mask of the mirrored body, so FrontalNet's
descriptor of the flipped mask is a second reading of the same body. A head with
``JointArgs.front_mirror`` reads both frontal descriptors (1536 inputs); FrontalNet
averages its two readings, the mirrored one mirrored back
(:meth:`~shapemask_studio.core.body_space.BodySpace.mirror`). The lateral mask has no
such twin: it shows the left leg only, which mirroring would make the right one.

Beyond the paper too, a joint head can read both framed inputs' coverage profiles
(``JointArgs.profiles``, :func:`mask_profiles`: the 128-px input summed along each row, down
each column and along each row's left half, which the branches' coarse dense blocks do not
resolve), also their outline readings (``JointArgs.outline``, :func:`mask_outline`: where each
row's and column's edges are, and the gaps between the limbs and the torso), and be one fully
connected layer, fitted in closed form as a ridge regression, instead of the paper's three
trained ones (``JointArgs.linear``). The shipped head since v10 reads the profiles and is one
layer; since v11 it reads the outlines too.

Since v12 the single-view nets predict the same way: FrontalNet and LateralNet each have a second
50-output layer, ``readout`` (``BranchArgs.readout``), fitted in closed form with the joint head over the
view's descriptor (FrontalNet: both readings of the frontal mask, ``readout_mirror``) and the view's
:func:`view_profiles` (coverage sums and outline readings). ``head`` stays the layer each branch was
trained with; weights made before v12 have no readout and predict through it.

Presets
-------
``paper``: exactly the above at stride 1 on the 128x128 mask.
``cpu`` (default, shipped): the same design, but the two first convolutions
have stride 2, so the dense blocks run at 32, 16 and 8 px instead of 128, 64
and 32 (about 16x fewer multiply-adds). Trainable on 2 CPU cores.
LateralNet of the ``cpu`` preset keeps only the central 64 of the 128 columns
(a profile spans at most ~32 of them) and its first convolution has
horizontal stride 1: the same cost, twice the horizontal resolution where the
body's depth is read. See :func:`branch_args`.

The networks regress *whitened* coefficients ``coeffs / sigma``.
"""

from __future__ import annotations

import contextlib
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from shapemask_studio.core.errors import quiet_warnings

N_COEFFS = 50
DESCRIPTOR = 512
PROFILE = 384  #: width of a view's coverage profiles (:func:`mask_profiles`)
OUTLINE = 1024  #: width of a view's outline readings (:func:`mask_outline`)
#: The heads' standardized inputs (the training rows' mean and spread) are clipped to this many spreads. A
#: reading that barely varied in training (its spread floored at 1e-3) can move by tens of pixels on a
#: hand-drawn mask, 1e4 spreads, and the body goes wild: with the v15 head 7 of 24,000 hand-drawn-like masks
#: of fresh bodies gave bodies off by 100-502 mm (scripts/probes/hand_drawn_floor.py's inputs). Clipped at 50,
#: none is off by more than 51 mm, and clean masks' bodies are the same to 0.001 mm (MODEL_CARD.md, "v15").
STANDARDIZED_CLIP = 50.0


@dataclass(frozen=True)
class BranchArgs:
    """Everything needed to rebuild a branch (stored in checkpoints)."""

    preset: str = "cpu"
    in_px: int = 128
    stem_channels: int = 16
    growth: int = 12
    layers_per_block: int = 3
    blocks: int = 3
    fc_hidden: int = 1024
    descriptor: int = DESCRIPTOR
    n_out: int = N_COEFFS
    dropout: float = 0.0
    crop_cols: int = 0  # keep only the central columns of the input; 0 = all
    first_stride_w: int = 0  # horizontal stride of the first convolution; 0 = as the vertical one
    #: the net's prediction comes from a second 50-output layer, ``readout``, fitted in closed form after
    #: the branch (``training.train.run_joint``) over the descriptor and the framed input's
    #: :func:`view_profiles`, standardized; ``head`` stays the layer the branch was trained with.
    #: False in weights made before it (v12).
    readout: bool = False
    #: the readout also reads the mirrored mask's descriptor (the frontal view, :func:`front_descriptors`)
    readout_mirror: bool = False

    @property
    def stem_stride(self) -> int:
        return 1 if self.preset == "paper" else 2

    @property
    def readout_width(self) -> int:
        """Width of the readout's input: the descriptor (twice with ``readout_mirror``) and the view's profiles."""
        return (2 if self.readout_mirror else 1) * self.descriptor + PROFILE + OUTLINE


def branch_args(preset: str, view: str) -> BranchArgs:
    """The architecture of a preset's branch for a view ("front" or "lateral")."""
    if preset not in ("cpu", "paper"):
        raise ValueError(f"unknown preset {preset!r}; known: cpu, paper")
    if preset == "cpu" and view == "lateral":
        return BranchArgs(preset=preset, crop_cols=64, first_stride_w=1)
    return BranchArgs(preset=preset)


class DenseLayer(nn.Module):
    def __init__(self, c_in: int, growth: int):
        super().__init__()
        self.body = nn.Sequential(nn.BatchNorm2d(c_in), nn.ReLU(inplace=True),
                                  nn.Conv2d(c_in, growth, 5, padding=2, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, self.body(x)], dim=1)


class Transition(nn.Sequential):
    def __init__(self, c_in: int, c_out: int):
        super().__init__(nn.BatchNorm2d(c_in), nn.ReLU(inplace=True), nn.Conv2d(c_in, c_out, 1, bias=False),
                         nn.MaxPool2d(2))


class Branch(nn.Module):
    """One view's network: mask (B, 1, 128, 128) -> descriptor (B, 512) -> coefficients (B, 50)."""

    def __init__(self, args: BranchArgs = BranchArgs()):
        super().__init__()
        self.args = args
        s = args.stem_stride
        sw = args.first_stride_w or s
        c = args.stem_channels
        layers: list[nn.Module] = [
            nn.Conv2d(1, c, 11, stride=(s, sw), padding=5, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 7, stride=s, padding=3, bias=False),
        ]
        rows = args.in_px // (s * s)
        cols = (args.crop_cols or args.in_px) // (sw * s)
        for _ in range(args.blocks):
            for _ in range(args.layers_per_block):
                layers.append(DenseLayer(c, args.growth))
                c += args.growth
            layers.append(Transition(c, c))  # the paper gives no compression factor
            rows, cols = rows // 2, cols // 2
        self.features = nn.Sequential(*layers)
        # The trunk's stages (the stem, then each dense block with its transition), as slices of
        # ``features``: the units that ``descriptor`` runs between two polls of ``should_stop``.
        stem, per_block = 4, args.layers_per_block + 1
        self._stages = [slice(0, stem)] + [slice(stem + b * per_block, stem + (b + 1) * per_block)
                                           for b in range(args.blocks)]
        self._frozen: list | None = None  # (stages..., fc) as frozen TorchScript graphs (freeze_for_inference)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(c * rows * cols, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.descriptor), nn.ReLU(inplace=True),
        )
        self.head = nn.Linear(args.descriptor, args.n_out)
        if args.readout:
            self.readout = nn.Linear(args.readout_width, args.n_out)
            self.register_buffer("readout_shift", torch.zeros(args.readout_width))
            self.register_buffer("readout_scale", torch.ones(args.readout_width))

    def read_out(self, desc: torch.Tensor, profile: torch.Tensor) -> torch.Tensor:
        """With ``args.readout``: the descriptor(s) (B, 512, or 1024 from :func:`front_descriptors` with
        ``readout_mirror``) and the view's :func:`view_profiles` (B, 1408) -> (B, 50) whitened coefficients."""
        w = (2 if self.args.readout_mirror else 1) * self.args.descriptor
        z = torch.cat([desc[:, :w], profile[:, :PROFILE + OUTLINE]], dim=1)
        z = (z - self.readout_shift) / self.readout_scale
        return self.readout(z.clamp(-STANDARDIZED_CLIP, STANDARDIZED_CLIP))

    def descriptor(self, mask: torch.Tensor, bf16_convs: bool = False,
                   should_stop: Callable[[], bool] | None = None) -> torch.Tensor | None:
        """(B, 1, H, W) float coverage in [0, 1] -> (B, 512).

        ``bf16_convs`` runs the convolutions under bf16 autocast (as they were
        trained; ~3x faster at batch 1 on a CPU with AMX) and the fully
        connected layers outside it: fp32, or the :class:`Int8Linear` layers
        that the Predictor swaps in (memory-bound, they gain nothing from bf16).
        ``should_stop() -> bool`` (inference) is polled after each stage of the
        trunk (the stem and each dense block); when it says True, the call returns None.
        """
        x = self._trunk_input(mask)
        if self._frozen is not None:  # freeze_for_inference: the same layers as TorchScript graphs
            *stages, fc = self._frozen
            for stage in stages:
                x = stage(x)
                if should_stop is not None and should_stop():
                    return None
            return fc(x)
        if self.bf16_trunk:  # its weights are bf16 already (to_bf16_trunk): no autocast casts on every call
            amp = contextlib.nullcontext()
        elif bf16_convs:
            amp = torch.autocast(mask.device.type, dtype=torch.bfloat16)
        else:  # (not autocast(enabled=False): that would switch off a caller's own autocast, as training's)
            amp = contextlib.nullcontext()
        with amp:
            for stage in self._stages:
                for i in range(stage.start, stage.stop):
                    x = self.features[i](x)
                if should_stop is not None and should_stop():
                    return None
        return self.fc(x.float() if (bf16_convs or self.bf16_trunk) else x)

    def _trunk_input(self, mask: torch.Tensor) -> torch.Tensor:
        """The input as the trunk takes it: the central columns (``crop_cols``), in the trunk's dtype."""
        if self.args.crop_cols:
            c0 = (mask.shape[-1] - self.args.crop_cols) // 2
            mask = mask[..., c0:c0 + self.args.crop_cols]
        return mask.to(torch.bfloat16) if self.bf16_trunk else mask

    def freeze_for_inference(self, example: torch.Tensor) -> "Branch":
        """Inference only: trace the trunk's stages and the fully connected layers into frozen
        TorchScript graphs, which ``descriptor`` then runs instead of the modules.

        Call it last (after :meth:`to_bf16_trunk` and :func:`quantize_linears`): the graphs hold
        the weights as constants and no longer follow the modules. They skip Python's per-layer
        work and let oneDNN fuse a few ops: the trunk of a branch at batch 1 took 1.3 instead of
        1.7 ms back to back, 3.6-4.7 instead of 4.4-6.2 ms on a cold core (ad-hoc timing,
        interleaved). The descriptor moves by a few bf16 rounding steps.

        The trunk's graphs are optimized with oneDNN Graph fusion on (:func:`_onednn_fusion`):
        it fuses each batch norm, ReLU and convolution into one oneDNN kernel, so a branch's
        trunk has about a third of the kernel launches. That halved the trunk at batch 1
        (1.75 -> 0.99 ms p50, ad-hoc timing, bf16 on this CPU). The fused graphs keep their own
        fallback for inputs of other shapes.

        ``torch.jit.freeze`` is deprecated in favour of ``torch.compile``, which on a CPU needs a
        C++ compiler at run time and compiles for seconds; the pinned torch runs it, and the
        Predictor falls back to the modules if tracing fails (:func:`freeze_branches`).

        Parameters
        ----------
        example : (B, 1, H, W) channels-last float input of the size and batch the branch will see
        """
        self.eval()
        with torch.inference_mode(), quiet_warnings(DeprecationWarning), _onednn_fusion():  # torch.jit's (see above)
            x = self._trunk_input(example)
            frozen = []
            for stage in self._stages:
                module = self.features[stage].eval()  # (a new Sequential starts in training mode)
                frozen.append(torch.jit.freeze(torch.jit.trace(module, x)))
                x = module(x)
            fc = (_FloatFC(self.fc) if self.bf16_trunk else self.fc).eval()
            frozen.append(torch.jit.freeze(torch.jit.trace(fc, x)))
            for _ in range(3):  # TorchScript's profiling executor optimizes a graph on its first calls
                y = self._trunk_input(example)
                for graph in frozen:
                    y = graph(y)
        self._frozen = frozen
        return self

    @property
    def bf16_trunk(self) -> bool:
        return self.features[0].weight.dtype == torch.bfloat16

    def to_bf16_trunk(self) -> "Branch":
        """For inference on a CPU with bf16 units: the convolution trunk's weights (and its batch
        norms') become bf16, so that no call casts them again. The fully connected layers stay as
        they are. On the shipped weights the bodies are as accurate as under bf16 autocast (to 0.006 mm
        of mean vertex error on the 1000 real-world bodies: tests/benchmarks/bench_inference_paths.py)."""
        self.features.to(torch.bfloat16)
        return self

    def forward(self, mask: torch.Tensor, bf16_convs: bool = False) -> torch.Tensor:
        """(B, 1, H, W) -> (B, 50) whitened coefficients."""
        return self.head(self.descriptor(mask, bf16_convs))


class _FloatFC(nn.Module):
    """The fully connected layers of a bf16 trunk's branch: its bf16 features in, fp32 out."""

    def __init__(self, fc: nn.Module):
        super().__init__()
        self.fc = fc

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x.float())


FrontalNet = Branch
LateralNet = Branch


@dataclass(frozen=True)
class JointArgs:
    descriptor: int = DESCRIPTOR
    hidden: int = 1024
    n_out: int = N_COEFFS
    dropout: float = 0.1
    #: the head also reads the frontal branch's descriptor of the mirrored frontal mask
    #: (:func:`front_descriptors`): 3 x 512 inputs instead of 2 x 512. False in weights made before it.
    front_mirror: bool = False
    #: the head also reads both framed inputs' coverage profiles (:func:`mask_profiles`, 2 x 384),
    #: and every input is standardized by the training set's mean and spread (``in_shift``,
    #: ``in_scale``). False in weights made before it.
    profiles: bool = False
    #: one fully connected layer (no hidden layers) instead of the paper's three, fitted in closed
    #: form as the ridge regression of the training set (``training.train.run_joint``). False in
    #: weights made before it.
    linear: bool = False
    #: the profiles also hold the inputs' outline readings (:func:`mask_outline`): each view's
    #: profile is 384 + 1024 wide. Needs ``profiles``. False in weights made before it.
    outline: bool = False
    #: with ``linear``: the width of the two hidden layers of a small MLP over the same standardized
    #: inputs whose output is added to the linear layer's (``res``), trained on what the ridge leaves
    #: (``training.train._train_residual``). 0 (none) in weights made before it.
    residual: int = 0

    def __post_init__(self):
        if self.outline and not self.profiles:
            raise ValueError("JointArgs.outline needs profiles=True")
        if self.residual and not self.linear:
            raise ValueError("JointArgs.residual corrects the linear head: it needs linear=True")

    @property
    def profile_width(self) -> int:
        """Width of a view's profile the head reads: 384, 1408 with ``outline``, 0 without ``profiles``."""
        return (PROFILE + (OUTLINE if self.outline else 0)) if self.profiles else 0

    @property
    def front_width(self) -> int:
        """Width of the frontal descriptor the head reads: 512, or 1024 with ``front_mirror``."""
        return (2 if self.front_mirror else 1) * self.descriptor

    @property
    def in_width(self) -> int:
        """Width of the head's input: the descriptors it reads, and the two profiles with ``profiles``."""
        return self.front_width + self.descriptor + 2 * self.profile_width


def mask_profiles(x: torch.Tensor) -> torch.Tensor:
    """Framed inputs (B, 1, 128, 128) or (B, 128, 128) -> (B, 384) coverage profiles: the coverage
    summed along each row (the body's width there, to a fraction of a pixel), down each column,
    and along each row's left half (the image's; the body's left and right sides apart).

    The branches' dense blocks run at 32 px and less (the ``cpu`` preset); these sums read the
    128-px input's outline to the sub-pixel, and a head that reads them too is more accurate
    (MODEL_CARD.md)."""
    x = x.reshape(-1, x.shape[-2], x.shape[-1]).float()
    half = x.shape[-1] // 2
    return torch.cat([x.sum(2), x.sum(1), x[:, :, :half].sum(2)], dim=1)


def mask_outline(x: torch.Tensor) -> torch.Tensor:
    """Framed inputs (B, 1, 128, 128) or (B, 128, 128) -> (B, 1024) readings of the outline, in pixels
    and to a fraction of one (coverage counts part of a pixel):

    - per row, the empty pixels before the body from the left and from the right (the outer edges);
    - per row, from the image's centre outwards on each side, the covered pixels before the first
      gap (the torso's half width where the arms hang apart) and the empty ones before the first
      covered (the gap between the legs);
    - per column, the empty pixels above and below the body.

    Unlike the sums of :func:`mask_profiles`, these tell where each edge is, not just how much is
    covered: the arms apart from the torso, the legs' inner edges, the lateral view's front and back.
    """
    a = x.detach().reshape(-1, x.shape[-2], x.shape[-1]).float().cpu().numpy()
    half = a.shape[-1] // 2

    # numpy's accumulate: torch's cummax/cummin took 5 ms a 128 px view on these CPUs, numpy 1 ms
    def empty_before(v: np.ndarray, axis: int) -> np.ndarray:
        return (1 - np.maximum.accumulate(v, axis)).sum(axis)

    def covered_before(v: np.ndarray, axis: int) -> np.ndarray:
        return np.minimum.accumulate(v, axis).sum(axis)

    left, right = a[:, :, :half][:, :, ::-1], a[:, :, half:]  # each side read from the centre outwards
    out = np.concatenate([empty_before(a, 2), empty_before(a[:, :, ::-1], 2),
                          covered_before(left, 2), covered_before(right, 2), empty_before(left, 2), empty_before(right, 2),
                          empty_before(a, 1), empty_before(a[:, ::-1], 1)], axis=1)
    return torch.from_numpy(out.astype(np.float32)).to(x.device)


def head_profiles(x: torch.Tensor, width: int) -> torch.Tensor:
    """A view's profiles as a head that reads ``width`` columns of them takes them (``JointArgs.profile_width``,
    ``BranchArgs.readout``): :func:`mask_profiles`, and with a ``width`` beyond them :func:`mask_outline` too."""
    return view_profiles(x) if width > PROFILE else mask_profiles(x)


def view_profiles(x: torch.Tensor) -> torch.Tensor:
    """Framed inputs -> (B, 1408): :func:`mask_profiles` followed by :func:`mask_outline`, what a branch's
    readout (``BranchArgs.readout``) and a joint head with ``outline`` read of a view."""
    return torch.cat([mask_profiles(x), mask_outline(x)], dim=1)


def flip_view_profiles(p: torch.Tensor) -> torch.Tensor:
    """:func:`view_profiles` of 128-px inputs (B, 1408) -> those of the same inputs flipped left-right,
    without reading them again: the columns' readings in reverse order, each row's left half what its
    right half was, and the left and right readings of the outline swapped."""
    n = p.shape[-1] // 11  # (128: three profiles and eight outline readings)
    blocks = list(p.split(n, dim=-1))
    rows, cols, left = blocks[:3]
    o = blocks[3:]  # from left, from right, covered left, right, empty left, right, from top, from bottom
    return torch.cat([rows, cols.flip(-1), rows - left,
                      o[1], o[0], o[3], o[2], o[5], o[4], o[6].flip(-1), o[7].flip(-1)], dim=-1)


class JointMaskNet(nn.Module):
    """The frontal descriptor (512, or 1024 with ``front_mirror``) and the lateral one (512)
    -> (B, 50) whitened coefficients; with ``profiles`` also both views' :func:`head_profiles`
    (:func:`mask_profiles`, and :func:`mask_outline` with ``outline``).

    The paper's head is three fully connected layers (``mlp``). With ``linear`` it is one
    (``fc``): the branches' descriptors are read out linearly by their own heads, and over the
    three descriptors and the profiles a ridge regression beat the three layers trained on the
    same rows (MODEL_CARD.md, "The v10 joint head"). With ``residual`` a small MLP over the same
    inputs (``res``) adds its correction: in the whole side silhouette the limbs overlap, and what
    the outline says of them there is not linear (MODEL_CARD.md, "v15")."""

    def __init__(self, args: JointArgs = JointArgs()):
        super().__init__()
        self.args = args
        if args.linear:
            self.fc = nn.Linear(args.in_width, args.n_out)
            if args.residual:
                h = args.residual
                self.res = nn.Sequential(
                    nn.Linear(args.in_width, h), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
                    nn.Linear(h, h), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
                    nn.Linear(h, args.n_out),
                )
                nn.init.zeros_(self.res[-1].weight)  # it starts as the linear head
                nn.init.zeros_(self.res[-1].bias)
        else:
            self.mlp = nn.Sequential(
                nn.Linear(args.in_width, args.hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
                nn.Linear(args.hidden, args.descriptor), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
                nn.Linear(args.descriptor, args.n_out),
            )
        if args.profiles:
            self.register_buffer("in_shift", torch.zeros(args.in_width))
            self.register_buffer("in_scale", torch.ones(args.in_width))

    def inputs(self, front_desc: torch.Tensor, lateral_desc: torch.Tensor,
               front_profile: torch.Tensor | None = None, lateral_profile: torch.Tensor | None = None) -> torch.Tensor:
        """What the layers read: the descriptors side by side, with ``profiles`` also the two profiles,
        all standardized (and clipped to :data:`STANDARDIZED_CLIP` spreads)."""
        z = [front_desc[:, :self.args.front_width], lateral_desc]
        if not self.args.profiles:
            return torch.cat(z, dim=1)
        if front_profile is None or lateral_profile is None:
            raise ValueError("this JointMaskNet reads the masks' profiles: pass front_profile and lateral_profile")
        w = self.args.profile_width  # (a head without ``outline`` takes view_profiles' first 384 columns too)
        z = (torch.cat(z + [front_profile[:, :w], lateral_profile[:, :w]], dim=1) - self.in_shift) / self.in_scale
        return z.clamp(-STANDARDIZED_CLIP, STANDARDIZED_CLIP)

    def forward(self, front_desc: torch.Tensor, lateral_desc: torch.Tensor,
                front_profile: torch.Tensor | None = None, lateral_profile: torch.Tensor | None = None) -> torch.Tensor:
        """``front_desc`` (B, 1024) from :func:`front_descriptors`; a head without ``front_mirror``
        reads only its first 512 columns (the unmirrored mask's), so it takes either. A head with
        ``profiles`` needs both views' :func:`head_profiles` (B, 384 or 1408) too."""
        z = self.inputs(front_desc, lateral_desc, front_profile, lateral_profile)
        if not self.args.linear:
            return self.mlp(z)
        return self.fc(z) + self.res(z) if self.args.residual else self.fc(z)


def front_descriptors(branch: Branch, mask: torch.Tensor, bf16_convs: bool = False,
                      should_stop: Callable[[], bool] | None = None, together: bool | None = None) -> torch.Tensor | None:
    """FrontalNet's descriptors of frontal masks and of the same masks mirrored left-right.

    (B, 1, H, W) -> (B, 1024): columns 0-511 are the mask's descriptor, 512-1023 the mirrored
    mask's (its last axis flipped: the mask of the mirrored body, whose left is on the image's
    left). ``together``: one call of the trunk at batch 2B (training's batches); else two calls
    at batch B. By default, two calls for a frozen branch (:meth:`Branch.freeze_for_inference`:
    its graphs are optimized for the batch they were traced at), one call otherwise.
    ``should_stop``: see :meth:`Branch.descriptor`.
    """
    if together is None:
        together = branch._frozen is None
    if together:
        d = branch.descriptor(torch.cat([mask, mask.flip(-1)]), bf16_convs, should_stop)
        if d is None:
            return None
        b = mask.shape[0]
        return torch.cat([d[:b], d[b:]], dim=1)
    d = branch.descriptor(mask, bf16_convs, should_stop)
    m = None if d is None else branch.descriptor(mask.flip(-1), bf16_convs, should_stop)
    return None if m is None else torch.cat([d, m], dim=1)


def fast_bf16_cpu() -> bool:
    """Whether this CPU has native bf16 units (AMX or AVX-512 BF16).

    Elsewhere oneDNN emulates bf16, slower than fp32, so inference stays fp32.
    ``SHAPEMASK_BF16=0`` or ``=1`` overrides the detection.
    """
    forced = os.environ.get("SHAPEMASK_BF16", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    try:
        if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
            return False
        flags = Path("/proc/cpuinfo").read_text().split()
    except (OSError, RuntimeError, AttributeError):
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


class Int8Linear(nn.Module):
    """Inference-only ``nn.Linear`` with int8 weights (symmetric, one scale per output row).

    Weight-only quantization: the product runs on bf16 activations and returns
    fp32, so a row's result does not depend on the batch it is in. At batch 1
    the fully connected layers are memory-bound (34 MB of fp32 weights, read
    afresh on every prediction); int8 weights are a quarter of that (the
    network went from 8 to 6.5 ms a prediction). The op,
    ``aten._weight_int8pack_mm``, is the one torchao's int8 weight-only
    quantization runs on; :func:`int8_linear_available` checks it first.
    """

    def __init__(self, linear: nn.Linear):
        super().__init__()
        if not self.supports(linear):
            raise ValueError(f"the int8 weight op needs a multiple of 16 inputs, not {linear.in_features}")
        w = linear.weight.detach().float()
        scale = w.abs().amax(dim=1).clamp_min(1e-12) / 127.0
        self.register_buffer("weight_int8", torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8))
        self.register_buffer("scale", scale.to(torch.bfloat16))
        bias = linear.bias.detach() if linear.bias is not None else torch.zeros(w.shape[0])
        self.register_buffer("bias", bias.float())
        self.in_features, self.out_features = linear.in_features, linear.out_features

    @staticmethod
    def supports(linear: nn.Linear) -> bool:
        # other widths crash the op or give wrong sums (measured in torch 2.13)
        return linear.in_features >= 16 and linear.in_features % 16 == 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.aten._weight_int8pack_mm(x.to(torch.bfloat16), self.weight_int8, self.scale).float() + self.bias


def quantize_linears(module: nn.Module, keep: tuple[str, ...] = ()) -> nn.Module:
    """Replace every ``nn.Linear`` inside ``module`` that the op supports by an :class:`Int8Linear`, in place;
    but not ``module``'s own children named in ``keep``."""
    for name, child in module.named_children():
        if name in keep:
            continue
        if isinstance(child, nn.Linear) and Int8Linear.supports(child):
            setattr(module, name, Int8Linear(child))
        else:
            quantize_linears(child)
    return module


def int8_linear_available() -> bool:
    """Whether this torch build runs :class:`Int8Linear` (a private aten op: checked, not assumed)."""
    try:
        x = torch.ones(1, 32, dtype=torch.bfloat16)
        y = torch.ops.aten._weight_int8pack_mm(x, torch.ones(8, 32, dtype=torch.int8), torch.ones(8, dtype=torch.bfloat16))
        return bool(torch.allclose(y.float(), torch.full((1, 8), 32.0)))
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


@contextlib.contextmanager
def _onednn_fusion():
    """oneDNN Graph fusion on for the TorchScript graphs optimized inside the block (their first
    calls), then back as it was. Outside the block, graphs already optimized keep their fused
    kernels; a torch without the switch runs the graphs unfused."""
    switch = getattr(torch.jit, "enable_onednn_fusion", None)
    state = getattr(torch.jit, "onednn_fusion_enabled", None)
    if switch is None or state is None:
        yield
        return
    before = state()
    try:
        switch(True)
    except RuntimeError:  # a torch built without oneDNN: the graphs stay unfused
        yield
        return
    try:
        yield
    finally:
        switch(before)


#: tracing switches process-wide settings (oneDNN fusion, the warnings filters): one tracer at a time
_TRACE_LOCK = threading.Lock()


def freeze_branches(*pairs: tuple[Branch, torch.Tensor]) -> bool:
    """:meth:`Branch.freeze_for_inference` on each ``(branch, example input)``, the example of the batch
    size it will run at; False (and the modules kept) if tracing fails. One call at a time in the process
    (two tracing side by side made each other's graphs differ: ``TracingCheckError``)."""
    try:
        with _TRACE_LOCK:
            for branch, example in pairs:
                branch.freeze_for_inference(example)
    except (RuntimeError, AttributeError, NotImplementedError,  # a torch without torch.jit, or an op it cannot trace
            torch.jit.TracingCheckError):  # (a trace whose graphs differ between calls: the modules do it right)
        for branch, _ in pairs:
            branch._frozen = None
        return False
    return True


def args_dict(args) -> dict:
    return asdict(args)
