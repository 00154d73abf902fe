"""FrontalNet, LateralNet and JointMaskNet (paper: "Network architecture", "Implementation details").

Each branch: an 11x11 then a 7x7 convolution, three dense blocks of three
BN-ReLU-Conv5x5 (pad 2) layers with growth rate 12, each followed by a
transition (BN-ReLU-Conv1x1 + 2x2 max-pool), then three fully connected layers,
the last 512 wide: that 512-d vector is the branch's *descriptor*. FrontalNet
and LateralNet end in their own 50-output layer; JointMaskNet concatenates the
two descriptors (1024) into three fully connected layers -> 50 coefficients.
ReLU everywhere but the last layer. The branches share no parameters.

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

from dataclasses import asdict, dataclass

import torch
from torch import nn

N_COEFFS = 50
DESCRIPTOR = 512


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

    @property
    def stem_stride(self) -> int:
        return 1 if self.preset == "paper" else 2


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
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(c * rows * cols, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.descriptor), nn.ReLU(inplace=True),
        )
        self.head = nn.Linear(args.descriptor, args.n_out)

    def descriptor(self, mask: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) float coverage in [0, 1] -> (B, 512)."""
        if self.args.crop_cols:
            c0 = (mask.shape[-1] - self.args.crop_cols) // 2
            mask = mask[..., c0:c0 + self.args.crop_cols]
        return self.fc(self.features(mask))

    def forward(self, mask: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) -> (B, 50) whitened coefficients."""
        return self.head(self.descriptor(mask))


FrontalNet = Branch
LateralNet = Branch


@dataclass(frozen=True)
class JointArgs:
    descriptor: int = DESCRIPTOR
    hidden: int = 1024
    n_out: int = N_COEFFS
    dropout: float = 0.1


class JointMaskNet(nn.Module):
    """Two 512-d descriptors -> (B, 50) whitened coefficients."""

    def __init__(self, args: JointArgs = JointArgs()):
        super().__init__()
        self.args = args
        self.mlp = nn.Sequential(
            nn.Linear(2 * args.descriptor, args.hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.hidden, args.descriptor), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.descriptor, args.n_out),
        )

    def forward(self, front_desc: torch.Tensor, lateral_desc: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([front_desc, lateral_desc], dim=1))


def args_dict(args) -> dict:
    return asdict(args)
