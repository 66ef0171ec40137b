"""Mantegna's Lévy steps: the scale constant, the tail index, determinism."""

from __future__ import annotations

import math

import pytest
import torch

from drivelog.train.core.levy import gaussian_steps, hill_tail_index, mantegna_sigma_u, mantegna_steps

torch.set_num_threads(1)

N_SAMPLES = 200_000


def test_sigma_u_at_one_and_a_half() -> None:
    assert mantegna_sigma_u(1.5) == pytest.approx(0.6966, abs=1e-4)


def test_sigma_u_at_one_is_one() -> None:
    # lam = 1: Gamma(2) sin(pi/2) / (Gamma(1) * 1 * 2^0) = 1.
    assert mantegna_sigma_u(1.0) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("lam", [0.0, 2.0, -1.0, math.nan])
def test_sigma_u_rejects_indices_outside_zero_two(lam: float) -> None:
    with pytest.raises(ValueError):
        mantegna_sigma_u(lam)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tail_index_matches_lambda(seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    levy = mantegna_steps((N_SAMPLES,), 1.5, generator)
    gauss = gaussian_steps((N_SAMPLES,), generator)
    levy_alpha = hill_tail_index(levy, top_fraction=0.01)
    gauss_alpha = hill_tail_index(gauss, top_fraction=0.01)
    assert levy_alpha == pytest.approx(1.5, abs=0.2)
    assert gauss_alpha > 4.0  # a Gaussian's top 1% looks like alpha ~ 9: light-tailed, clearly apart


def test_heavier_tail_for_smaller_lambda() -> None:
    generator = torch.Generator().manual_seed(7)
    alpha_08 = hill_tail_index(mantegna_steps((N_SAMPLES,), 0.8, generator))
    assert alpha_08 == pytest.approx(0.8, abs=0.2)


def test_steps_are_finite_with_shape_and_dtype() -> None:
    steps = mantegna_steps((3, 5, 7), 1.5, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert steps.shape == (3, 5, 7)
    assert steps.dtype == torch.float64
    assert torch.isfinite(steps).all()


def test_deterministic_under_seeded_generator() -> None:
    first = mantegna_steps((1000,), 1.5, torch.Generator().manual_seed(42))
    second = mantegna_steps((1000,), 1.5, torch.Generator().manual_seed(42))
    other = mantegna_steps((1000,), 1.5, torch.Generator().manual_seed(43))
    assert torch.equal(first, second)
    assert not torch.equal(first, other)


def test_no_global_rng_use() -> None:
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    mantegna_steps((100,), 1.5, torch.Generator().manual_seed(1))
    gaussian_steps((100,), torch.Generator().manual_seed(1))
    assert torch.equal(torch.rand(3), expected)
