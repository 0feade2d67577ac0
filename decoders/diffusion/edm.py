"""EDM (Karras et al. 2022, "Elucidating the Design Space of Diffusion-Based Generative
Models"): preconditioning, the training noise distribution, the loss weight, and sampling
through diffusers' EDM schedulers.

With data y of std sigma_data and x = y + sigma * n, the denoiser is (EDM Table 1)

    D(x; sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x; c_noise(sigma))
    c_skip = sd^2 / (sigma^2 + sd^2)          c_out = sigma sd / sqrt(sigma^2 + sd^2)
    c_in   = 1 / sqrt(sigma^2 + sd^2)         c_noise = ln(sigma) / 4

trained with ln sigma ~ N(P_mean, P_std^2) and weight lambda(sigma) = 1 / c_out^2, so that
lambda ||D - y||^2 = ||F - (y - c_skip x) / c_out||^2 has unit scale at every sigma (EDM eq. 8).
diffusers' EDMEulerScheduler / EDMDPMSolverMultistepScheduler use the same c_in, c_noise and
c_skip/c_out (``precondition_outputs``), so a network trained here samples with them unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def edm_coefficients(sigma: torch.Tensor, sigma_data: float) -> tuple[torch.Tensor, ...]:
    """(c_skip, c_out, c_in, c_noise), each shaped like ``sigma``."""
    s2, d2 = sigma**2, sigma_data**2
    c_skip = d2 / (s2 + d2)
    c_out = sigma * sigma_data / (s2 + d2).sqrt()
    c_in = 1.0 / (s2 + d2).sqrt()
    c_noise = 0.25 * sigma.log()
    return c_skip, c_out, c_in, c_noise


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """lambda(sigma) = (sigma^2 + sd^2) / (sigma sd)^2 = 1 / c_out^2."""
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


def training_sigmas(
    n: int, p_mean: float, p_std: float, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """n sigmas from the log-normal training distribution: ln sigma ~ N(p_mean, p_std^2)."""
    return (p_mean + p_std * torch.randn(n, generator=generator, device=device)).exp()


def expand_as(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(N,) -> (N, 1, ..., 1) broadcastable against x (N, ...)."""
    return v.reshape(-1, *([1] * (x.ndim - 1)))


def make_scheduler(kind: str, sigma_min: float, sigma_max: float, sigma_data: float, rho: float):
    """A fresh diffusers EDM scheduler (Karras sigma schedule, final sigma 0)."""
    from diffusers import EDMDPMSolverMultistepScheduler, EDMEulerScheduler

    cls = {"euler": EDMEulerScheduler, "dpmsolver": EDMDPMSolverMultistepScheduler}[kind]
    return cls(sigma_min=sigma_min, sigma_max=sigma_max, sigma_data=sigma_data, rho=rho)


def sample(
    network: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    shape: tuple[int, ...],
    steps: int,
    scheduler,
    generator: torch.Generator | None = None,
    device=None,
) -> torch.Tensor:
    """Run the probability-flow ODE from sigma_max to 0 in ``steps`` network calls.

    ``network(scaled_x, c_noise)`` (c_noise of shape (1,)) returns the raw output F of the preconditioned
    denoiser; the scheduler applies c_skip/c_out and takes the step.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    scheduler.set_timesteps(steps, device=device)
    # 1. start from pure noise at sigma_max (EDM: x_0 ~ N(0, sigma_max^2 I))
    x = torch.randn(shape, generator=generator, device=device) * scheduler.sigmas[0].to(device)
    for t in scheduler.timesteps:
        # 2. precondition the input (x * c_in) and predict F at c_noise = t
        scaled = scheduler.scale_model_input(x, t)
        out = network(scaled, t.to(x.dtype).reshape(1))
        # 3. scheduler: D = c_skip x + c_out F, then the Euler / DPM-Solver step to the next sigma
        x = scheduler.step(out, t, x).prev_sample
    return x
