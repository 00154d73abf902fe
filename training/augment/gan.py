"""Augmentation by a GAN over body coefficients (paper, "Generative adversarial network").

A BEGAN (Berthelot, Schumm & Metz 2017, "BEGAN: Boundary Equilibrium
Generative Adversarial Networks"), with small MLPs since the data are 50
numbers, not images:

- the generator ``G`` maps a latent ``z ~ U(-1, 1)^30`` to the 50 *whitened*
  coefficients ``x = coeffs / sigma`` (whitened so that every component counts
  alike in the losses; raw coefficients span 30x in scale);
- the discriminator ``D`` is an auto-encoder; its loss on a sample is the
  reconstruction error ``L(v) = mean |v - D(v)|``;
- ``L_D = L(x) - k_t L(G(z_D))``, ``L_G = L(G(z_G))``, and
  ``k_{t+1} = clip(k_t + lambda_k (gamma L(x) - L(G(z_G))), 0, 1)`` keeps the
  two in equilibrium ``E[L(G(z))] = gamma E[L(x)]``: ``gamma`` trades diversity
  (high) against realism (low);
- convergence: ``M_global = L(x) + |gamma L(x) - L(G(z_G))|``, which falls as
  training converges (BEGAN, Sec. 3.4.1).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class BeganParams:
    """Hyper-parameters of :func:`train_began` (defaults: the stage's)."""

    latent_dim: int = 30  # paper: 30-dimensional uniform input
    hidden: int = 256  # width of the MLPs' hidden layers
    # The auto-encoder's bottleneck: >= 50 lets it learn the identity (no signal,
    # the generator collapses); far below 50 the generator learns to shrink the
    # directions the bottleneck drops. 40 gave the most even spread.
    code_dim: int = 40
    steps: int = 4000  # optimizer steps of each network
    batch: int = 256
    lr: float = 2e-4  # Adam, halved at 50% and 75% of the steps
    gamma: float = 0.9  # diversity ratio: E[L(G(z))] = gamma E[L(x)] at equilibrium
    lambda_k: float = 1e-2  # learning rate of k_t (BEGAN: 1e-3, for ~10x more steps)
    seed: int = 0
    log_every: int = 50  # steps between history records
    # Tiny matmuls gain nothing from more threads, and on a shared machine extra
    # threads make them far slower (spin-waiting on busy cores).
    threads: int = 1


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch intra-op threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    # ELU as in BEGAN; a linear output since whitened coefficients are unbounded.
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(),
                         nn.Linear(hidden, n_out))


class Generator(nn.Module):
    """``z (B, latent_dim) in [-1, 1] -> (B, n_coeffs)`` whitened coefficients."""

    def __init__(self, latent_dim: int, hidden: int, n_coeffs: int):
        super().__init__()
        self.latent_dim = latent_dim
        self.net = _mlp(latent_dim, hidden, n_coeffs)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


class AutoEncoder(nn.Module):
    """The BEGAN discriminator: ``(B, n) -> (B, n)`` through a ``code_dim`` bottleneck."""

    def __init__(self, n_coeffs: int, hidden: int, code_dim: int):
        super().__init__()
        self.encoder = _mlp(n_coeffs, hidden, code_dim)
        self.decoder = _mlp(code_dim, hidden, n_coeffs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


def reconstruction_loss(d: AutoEncoder, v: torch.Tensor) -> torch.Tensor:
    """BEGAN's ``L(v)``: mean absolute auto-encoder error over a batch (scalar)."""
    return (v - d(v)).abs().mean()


def train_began(x_white: np.ndarray, params: BeganParams = BeganParams()) -> tuple[Generator, dict]:
    """Train a BEGAN on whitened coefficients.

    Parameters
    ----------
    x_white : (B, k) float
        Training data, ``coeffs / sigma``.
    params : BeganParams

    Returns
    -------
    generator : Generator
        In eval mode.
    history : dict
        ``step``, ``m_global``, ``k_t``, ``loss_real``, ``loss_fake``: lists
        sampled every ``log_every`` steps (each a mean over those steps), and
        ``m_global_final``: the mean ``M_global`` over the last 10% of the steps.
    """
    with torch_threads(params.threads):
        return _train(x_white, params)


def _train(x_white: np.ndarray, params: BeganParams) -> tuple[Generator, dict]:
    p = params
    x = torch.as_tensor(np.asarray(x_white, np.float32))
    n, k = x.shape
    gen = torch.Generator().manual_seed(p.seed)
    # Initialize the weights from the seed without touching torch's global RNG.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(p.seed)
        g = Generator(p.latent_dim, p.hidden, k)
        d = AutoEncoder(k, p.hidden, p.code_dim)
    opt_g = torch.optim.Adam(g.parameters(), lr=p.lr, betas=(0.5, 0.999))
    opt_d = torch.optim.Adam(d.parameters(), lr=p.lr, betas=(0.5, 0.999))
    milestones = [int(p.steps * 0.5), int(p.steps * 0.75)]
    sched_g = torch.optim.lr_scheduler.MultiStepLR(opt_g, milestones, gamma=0.5)
    sched_d = torch.optim.lr_scheduler.MultiStepLR(opt_d, milestones, gamma=0.5)

    k_t = 0.0
    hist = {"step": [], "m_global": [], "k_t": [], "loss_real": [], "loss_fake": []}
    acc = np.zeros(3)
    tail = []
    tail_from = int(p.steps * 0.9)
    for step in range(1, p.steps + 1):
        real = x[torch.randint(n, (p.batch,), generator=gen)]
        z_d = torch.rand(p.batch, p.latent_dim, generator=gen) * 2 - 1
        z_g = torch.rand(p.batch, p.latent_dim, generator=gen) * 2 - 1

        loss_real = reconstruction_loss(d, real)
        loss_fake_d = reconstruction_loss(d, g(z_d).detach())
        opt_d.zero_grad(set_to_none=True)
        (loss_real - k_t * loss_fake_d).backward()
        opt_d.step()

        loss_fake_g = reconstruction_loss(d, g(z_g))
        opt_g.zero_grad(set_to_none=True)
        loss_fake_g.backward()
        opt_g.step()
        sched_d.step()
        sched_g.step()

        lr_, lf = float(loss_real.detach()), float(loss_fake_g.detach())
        balance = p.gamma * lr_ - lf
        k_t = min(max(k_t + p.lambda_k * balance, 0.0), 1.0)
        m_global = lr_ + abs(balance)
        acc += (m_global, lr_, lf)
        if step > tail_from:
            tail.append(m_global)
        if step % p.log_every == 0 or step == p.steps:
            cnt = (step - 1) % p.log_every + 1
            hist["step"].append(step)
            hist["m_global"].append(acc[0] / cnt)
            hist["loss_real"].append(acc[1] / cnt)
            hist["loss_fake"].append(acc[2] / cnt)
            hist["k_t"].append(k_t)
            acc[:] = 0
    hist["m_global_final"] = float(np.mean(tail)) if tail else float(hist["m_global"][-1])
    g.eval()
    return g, hist


def sample(generator: Generator, n: int, seed: int, batch: int = 8192) -> np.ndarray:
    """Draw ``n`` whitened coefficient vectors, ``(n, k) float32``, from ``generator``."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    with torch.no_grad():
        for s in range(0, n, batch):
            m = min(batch, n - s)
            out.append(generator(torch.rand(m, generator.latent_dim, generator=gen) * 2 - 1).numpy())
    k = generator.net[-1].out_features
    return np.concatenate(out) if out else np.zeros((0, k), np.float32)


def spread_stats(sample_white: np.ndarray, data_white: np.ndarray, max_points: int = 4000,
                 seed: int = 0) -> dict:
    """How the GAN's samples spread compared with the data (mode collapse, copying).

    Parameters
    ----------
    sample_white, data_white : (S, k), (B, k) float
        Generated and training whitened coefficients.

    Returns
    -------
    dict
        ``std_ratio_mean/min/max``: per-component std of the samples over that
        of the data; ``nn_sample_to_data``: median distance of a sample to its
        nearest training body; ``nn_data_to_data``: the same for training bodies
        among themselves (a copying GAN has the first far below the second).
    """
    rng = np.random.default_rng(seed)
    s = np.asarray(sample_white, np.float64)
    x = np.asarray(data_white, np.float64)
    ratio = s.std(axis=0) / x.std(axis=0)
    s_sub = s[rng.permutation(len(s))[:max_points]]
    x_idx = rng.permutation(len(x))[:max_points]

    def nn_dist(a: np.ndarray, b: np.ndarray, self_idx: np.ndarray | None = None) -> np.ndarray:
        d2 = (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None]
        if self_idx is not None:  # a body is not its own neighbour
            d2[np.arange(len(a)), self_idx] = np.inf
        return np.sqrt(np.maximum(d2.min(axis=1), 0.0))

    return {"std_ratio_mean": float(ratio.mean()), "std_ratio_min": float(ratio.min()),
            "std_ratio_max": float(ratio.max()),
            "nn_sample_to_data": float(np.median(nn_dist(s_sub, x))),
            "nn_data_to_data": float(np.median(nn_dist(x[x_idx], x, x_idx)))}
