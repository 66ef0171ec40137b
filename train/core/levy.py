"""Random steps for the parameter perturbation of LFPPO: Lévy-stable (Mantegna) and, for the ablation, Gaussian.

Both draw only from the ``torch.Generator`` they are given (never the global RNG), on the CPU, in float64, and
return the requested dtype: the same generator state gives the same steps bit for bit on every machine.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

Shape = Sequence[int] | torch.Size


def mantegna_sigma_u(lam: float) -> float:
    """Standard deviation of Mantegna's numerator u for Lévy index ``lam`` in (0, 2).

    sigma_u = [Gamma(1 + lam) sin(pi lam / 2) / (Gamma((1 + lam) / 2) lam 2^((lam - 1) / 2))]^(1 / lam);
    about 0.6966 at lam = 1.5.
    """
    if not 0.0 < lam < 2.0:
        raise ValueError(f"Lévy index must be in (0, 2), got {lam}")
    numerator = math.gamma(1.0 + lam) * math.sin(math.pi * lam / 2.0)
    denominator = math.gamma((1.0 + lam) / 2.0) * lam * 2.0 ** ((lam - 1.0) / 2.0)
    return (numerator / denominator) ** (1.0 / lam)


def mantegna_steps(
    shape: Shape, lam: float, generator: torch.Generator, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Lévy-stable steps of index ``lam`` by Mantegna's algorithm: u / |v|^(1 / lam), u ~ N(0, sigma_u²), v ~ N(0, 1).

    Tail: P(|step| > x) ~ x^(-lam), so the variance is infinite for lam < 2; callers clip. ``generator`` must be a
    CPU generator; u is drawn before v, ``shape`` values each. Returns a CPU tensor of ``shape`` and ``dtype``.
    """
    sigma_u = mantegna_sigma_u(lam)
    u = torch.randn(tuple(shape), generator=generator, dtype=torch.float64) * sigma_u
    v = torch.randn(tuple(shape), generator=generator, dtype=torch.float64)
    # |v| == 0 would give inf; the smallest normal float64 keeps the step finite (and huge, as it should be).
    denominator = v.abs().clamp_min(torch.finfo(torch.float64).tiny).pow(1.0 / lam)
    return (u / denominator).to(dtype)


def gaussian_steps(
    shape: Shape, generator: torch.Generator, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Standard normal steps N(0, 1), the light-tailed control of the ``ppo_gauss`` ablation; CPU tensor."""
    return torch.randn(tuple(shape), generator=generator, dtype=torch.float64).to(dtype)


def hill_tail_index(samples: torch.Tensor, top_fraction: float = 0.01) -> float:
    """Hill's estimator of the tail index alpha of |samples| from its largest ``top_fraction`` order statistics.

    alpha_hat = 1 / mean(log(X_(i) / X_(k+1))) over the k largest |X|; about lam for Lévy steps, large (> 4) for
    Gaussian ones. A diagnostic for tests and reports.
    """
    magnitudes = samples.detach().abs().flatten().to(torch.float64)
    k = max(1, int(magnitudes.numel() * top_fraction))
    if k + 1 > magnitudes.numel():
        raise ValueError(f"need more than {k} samples for the Hill estimator, got {magnitudes.numel()}")
    top = torch.topk(magnitudes, k + 1).values  # descending
    log_excess = torch.log(top[:k] / top[k])
    return float(1.0 / log_excess.mean())
