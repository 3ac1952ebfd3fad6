"""Cosine DDPM schedule, DDPM / DDIM samplers and flow-matching Euler, against closed forms."""

import math
from dataclasses import fields

import pytest
import torch

from diffhead.schedules import (
    CosineSchedule,
    StepCoefficients,
    ddpm_denoise,
    euler_integrate,
    flow_interpolate,
    flow_times,
)


def test_alpha_bar_strictly_decreasing_in_unit_interval_and_consistent():
    s = CosineSchedule(100)
    ab = s.alpha_bar.double()
    assert ab.shape == (100,)
    assert torch.all(ab > 0) and torch.all(ab <= 1)
    assert torch.all(ab[1:] < ab[:-1])
    assert ab[0] > 0.999 and ab[-1] < 1e-3
    assert torch.all(s.beta > 0) and torch.all(s.beta <= 0.999)
    assert torch.allclose(s.alpha_bar, torch.cumprod(1 - s.beta.double(), 0).float())
    assert torch.allclose(s.sqrt_alpha_bar**2, s.alpha_bar)
    assert torch.allclose(s.sqrt_one_minus_alpha_bar**2, 1 - s.alpha_bar)
    assert torch.all(s.posterior_variance <= s.beta) and s.posterior_variance[0] == 0
    # closed form (Nichol & Dhariwal) wherever beta was not clipped
    f = [math.cos((k / 100 + 0.008) / 1.008 * math.pi / 2) ** 2 for k in range(101)]
    for k in range(99):
        assert ab[k].item() == pytest.approx(f[k + 1] / f[0], rel=1e-6)
    assert s.state_dict() == {}  # derived buffers are not saved


def test_add_noise_moments():
    s = CosineSchedule(100)
    g = torch.Generator().manual_seed(0)
    n = 200_000
    x0 = torch.tensor([0.7, -0.3])
    for k in (0, 30, 70, 99):
        eps = torch.randn(n, 2, generator=g)
        a = s.add_noise(x0.expand(n, 2), eps, torch.full((n,), k))
        ab = s.alpha_bar[k].item()
        tol = 5 * math.sqrt((1 - ab) / n) + 1e-7
        assert torch.allclose(a.mean(0), math.sqrt(ab) * x0, atol=tol)
        assert torch.allclose(a.var(0), torch.full((2,), 1 - ab), rtol=0.02, atol=1e-6)


def test_ddim_trailing_spacing():
    s = CosineSchedule(100)
    assert s.ddim_coefficients(10).k == (99, 89, 79, 69, 59, 49, 39, 29, 19, 9)
    assert s.ddim_coefficients(1).k == (99,)
    assert s.ddim_coefficients(100).k == tuple(range(99, -1, -1))
    assert s.ddpm_coefficients().k == tuple(range(99, -1, -1))
    assert not any(s.ddim_coefficients(10).sigma)
    assert s.ddpm_coefficients().sigma[-1] == 0 and all(s.ddpm_coefficients().sigma[:-1])


def gaussian_oracle(s: CosineSchedule, coef, mu: float, std: float):
    """The exact noise prediction E[eps | a_k] for data x0 ~ N(mu, std^2 I)."""

    def eps(a: torch.Tensor, i: int) -> torch.Tensor:
        ab = s.alpha_bar.double()[coef.k[i]].item()
        return math.sqrt(1 - ab) * (a - math.sqrt(ab) * mu) / (ab * std**2 + 1 - ab)

    return eps


@pytest.mark.parametrize("steps", [None, 50, 100])  # None: the ancestral DDPM chain
def test_samplers_with_the_exact_denoiser_reproduce_the_data_distribution(steps):
    s = CosineSchedule(100)
    coef = s.ddpm_coefficients() if steps is None else s.ddim_coefficients(steps)
    g = torch.Generator().manual_seed(0)
    n, mu, std = 40_000, 0.2, 0.3
    a = torch.randn(n, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(len(coef.k), n, 2, generator=g, dtype=torch.float64)
    x = ddpm_denoise(gaussian_oracle(s, coef, mu, std), a, coef, noise)
    assert x.mean().item() == pytest.approx(mu, abs=0.005)
    assert x.std().item() == pytest.approx(std, rel=0.06)  # first-order sampler bias ~2-5%


def one_step(coef: StepCoefficients, i: int) -> StepCoefficients:
    return StepCoefficients(*(getattr(coef, f.name)[i : i + 1] for f in fields(coef)))


def test_each_step_is_the_papers_ddpm_update_and_the_textbook_ddim_one():
    """With x0_hat inside [-1, 1] (no clipping) every step equals the eps-form update:
    DDPM (paper eq. 15): a_{k-1} = (a_k - beta_k / sqrt(1 - ab_k) eps) / sqrt(alpha_k) + sigma_k z
    DDIM (eta = 0): a_prev = sqrt(ab_prev) x0_hat + sqrt(1 - ab_prev) eps."""
    s = CosineSchedule(100)
    ab, alpha = s.alpha_bar.double(), s.alpha.double()
    sigma = s.posterior_variance.double().sqrt()
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(64, 4, generator=g, dtype=torch.float64) * 1.8 - 0.9
    e = torch.randn(64, 4, generator=g, dtype=torch.float64)
    z = torch.randn(1, 64, 4, generator=g, dtype=torch.float64)
    ddpm, ddim = s.ddpm_coefficients(), s.ddim_coefficients(10)
    for i, k in enumerate(ddpm.k):
        a = ab[k].sqrt() * x0 + (1 - ab[k]).sqrt() * e
        want = (a - (1 - alpha[k]) / (1 - ab[k]).sqrt() * e) / alpha[k].sqrt() + sigma[k] * z[0]
        got = ddpm_denoise(lambda a, j: e, a, one_step(ddpm, i), z)
        assert torch.allclose(got, want, atol=1e-5), k
    for i, k in enumerate(ddim.k):
        a = ab[k].sqrt() * x0 + (1 - ab[k]).sqrt() * e
        ab_prev = ab[ddim.k[i + 1]] if i + 1 < len(ddim.k) else torch.tensor(1.0).double()
        want = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * e
        got = ddpm_denoise(lambda a, j: e, a, one_step(ddim, i))
        assert torch.allclose(got, want, atol=1e-5), k


def test_samplers_with_the_exact_denoiser_of_a_point_land_on_it():
    s = CosineSchedule(100)
    x0 = torch.tensor([[0.5, -0.25, 0.0]], dtype=torch.float64)
    for coef in (s.ddpm_coefficients(), s.ddim_coefficients(10), s.ddim_coefficients(3)):

        def eps(a, i, coef=coef):
            ab = s.alpha_bar.double()[coef.k[i]].item()
            return (a - math.sqrt(ab) * x0) / math.sqrt(1 - ab)

        g = torch.Generator().manual_seed(1)
        a = torch.randn(1, 3, generator=g, dtype=torch.float64)
        noise = torch.randn(len(coef.k), 1, 3, generator=g, dtype=torch.float64)
        # float32-rounded alpha_bar in the oracle vs float64 coefficients: ~1e-7
        assert torch.allclose(ddpm_denoise(eps, a, coef, noise), x0, atol=1e-6)


def test_ddim_is_deterministic_and_ddpm_needs_noise():
    s = CosineSchedule(100)
    coef = s.ddim_coefficients(10)
    a = torch.randn(4, 3)
    model = lambda a, i: torch.tanh(a) * (i + 1) / 10  # noqa: E731
    assert torch.equal(ddpm_denoise(model, a, coef), ddpm_denoise(model, a, coef))
    with pytest.raises(ValueError, match="pass noise"):
        ddpm_denoise(model, a, s.ddpm_coefficients())


def test_bad_steps_are_rejected_and_coefficients_are_cached():
    s = CosineSchedule(100)
    for bad in (0, 101, 2.0, True):
        with pytest.raises(
            ValueError, match=r"ddim steps must be an int in \[1, num_train_steps=100\]"
        ):
            s.ddim_coefficients(bad)
    assert s.ddim_coefficients(7) is s.ddim_coefficients(7)
    assert s.ddpm_coefficients() is s.ddpm_coefficients()
    with pytest.raises(ValueError, match="num_steps"):
        CosineSchedule(0)


@pytest.mark.parametrize("steps", [1, 3, 7])
def test_euler_integrates_a_constant_velocity_exactly(steps):
    z0 = torch.tensor([[0.25, -1.0, 2.0]], dtype=torch.float64)
    c = torch.tensor([[1.5, 0.5, -3.0]], dtype=torch.float64)
    calls = []

    def velocity(z, i):
        calls.append(i)
        return c

    assert torch.allclose(euler_integrate(velocity, z0, steps), z0 + c, atol=1e-15, rtol=0)
    assert calls == list(range(steps))


def test_euler_on_the_exact_flow_of_a_point_lands_on_it():
    # For data x, the flow-matching velocity field is u(z, t) = (x - z) / (1 - t).
    x = torch.tensor([[0.3, -0.7]], dtype=torch.float64)
    t = flow_times(5)
    assert t.tolist() == [0.0, 0.2, 0.4, 0.6, 0.8]
    z = euler_integrate(lambda z, i: (x - z) / (1 - t[i]), torch.randn(1, 2).double(), 5)
    assert torch.allclose(z, x, atol=1e-12)


def test_flow_interpolation_endpoints():
    x, eps = torch.randn(3, 2, 4), torch.randn(3, 2, 4)
    assert torch.equal(flow_interpolate(x, eps, torch.zeros(3)), eps)
    assert torch.equal(flow_interpolate(x, eps, torch.ones(3)), x)
    mid = flow_interpolate(x, eps, torch.full((3,), 0.25))
    assert torch.allclose(mid, 0.25 * x + 0.75 * eps)


def test_an_exact_clean_action_model_lands_on_the_point_in_one_step_or_many():
    s = CosineSchedule(100)
    x0 = torch.tensor([[0.5, -0.25, 0.0]], dtype=torch.float64)
    a = torch.randn(1, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    for coef in (s.ddim_coefficients(1), s.ddim_coefficients(10)):
        got = ddpm_denoise(lambda a, i: x0.clone(), a, coef, x0_model=True)
        assert torch.allclose(got, x0, atol=1e-12)
