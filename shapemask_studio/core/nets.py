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

    @property
    def stem_stride(self) -> int:
        return 1 if self.preset == "paper" else 2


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
        c = args.stem_channels
        layers: list[nn.Module] = [
            nn.Conv2d(1, c, 11, stride=s, padding=5, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 7, stride=s, padding=3, bias=False),
        ]
        px = args.in_px // (s * s)
        for _ in range(args.blocks):
            for _ in range(args.layers_per_block):
                layers.append(DenseLayer(c, args.growth))
                c += args.growth
            layers.append(Transition(c, c))  # the paper gives no compression factor
            px //= 2
        self.features = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(c * px * px, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.fc_hidden), nn.ReLU(inplace=True), nn.Dropout(args.dropout),
            nn.Linear(args.fc_hidden, args.descriptor), nn.ReLU(inplace=True),
        )
        self.head = nn.Linear(args.descriptor, args.n_out)

    def descriptor(self, mask: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) float coverage in [0, 1] -> (B, 512)."""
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
