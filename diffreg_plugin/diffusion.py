"""Noise schedules, noise models, the forward process ``q_sample`` and a DDIM/DDPM sampler.

The state being diffused is a matching matrix ``x0 (B, M, N)``; everything here is shape-agnostic
beyond the leading batch dimension. Schedules are kept in float64 whatever the module's dtype:
``1 - alpha_bar`` near t = 0 and ``alpha_bar`` near t = T are too small for fp16/bf16.

Conventions:

- ``t`` is an int64 tensor ``(B,)`` in ``[0, T)``, one timestep per item.
- ``t = -1`` denotes the clean end, ``alpha_bar(-1) = 1``; DDIM's last step jumps there.
- ``x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps`` with eps from a noise model ("gaussian", or
  Diff-Reg's "rigid" f(eps) = (|eps| mod 1) sign(eps) eta).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from diffreg_plugin._checks import check_tensor, is_tracing

SCHEDULES = ("cosine", "linear")
NOISE_MODELS = ("gaussian", "rigid")
X0_UPDATES = ("soft", "hard")
RENOISE = ("ddim", "fresh")
SPACINGS = ("trailing", "quadratic", "linspace", "diffreg")

_DDPM_T = 1000  # the T that DDPM's linear beta range (1e-4, 0.02) was tuned for


# ----- schedules ---------------------------------------------------------------------------------
class NoiseSchedule(nn.Module):
    """A variance schedule ``betas`` and ``alphas_cumprod`` (alpha bar), both float64, (T,).

    Args:
        kind: "cosine" (Nichol & Dhariwal 2021, as the official Diff-Reg code) or "linear" (DDPM).
        num_timesteps: T, the number of diffusion steps.
        cosine_s: the cosine schedule's offset s.
        beta_start: first linear beta for T = 1000 (scaled by 1000 / T for other T).
        beta_end: last linear beta for T = 1000 (scaled by 1000 / T for other T).
        max_beta: betas are clipped to this value (keeps alpha bar > 0 at t = T - 1).

    The buffers are non-persistent (they are a function of the arguments, not learned state) and
    stay float64 through ``.half()``, ``.float()`` and ``.to(dtype)``; only their device follows.
    """

    betas: Tensor
    alphas_cumprod: Tensor

    def __init__(
        self,
        kind: str = "cosine",
        num_timesteps: int = 1000,
        *,
        cosine_s: float = 0.008,
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        max_beta: float = 0.999,
    ) -> None:
        super().__init__()
        if kind not in SCHEDULES:
            raise ValueError(f"kind: unknown schedule {kind!r}; expected one of {SCHEDULES}")
        if isinstance(num_timesteps, bool) or not isinstance(num_timesteps, int):
            raise TypeError(f"num_timesteps: expected an int, got {type(num_timesteps).__name__}")
        if num_timesteps < 1:
            raise ValueError(f"num_timesteps: expected >= 1, got {num_timesteps}")
        if not 0.0 < max_beta < 1.0:
            raise ValueError(f"max_beta: expected a value in (0, 1), got {max_beta}")
        if kind == "linear" and not 0.0 < beta_start <= beta_end:
            raise ValueError(
                f"beta_start, beta_end: expected 0 < start <= end, got {beta_start}, {beta_end}"
            )
        if kind == "cosine" and not cosine_s >= 0.0:
            raise ValueError(f"cosine_s: expected >= 0, got {cosine_s}")
        self.kind = kind
        self.num_timesteps = num_timesteps
        self.cosine_s = float(cosine_s)
        self.beta_start = float(beta_start)
        self.beta_end = float(beta_end)
        self.max_beta = float(max_beta)
        betas, alphas_cumprod = self._closed_form(torch.device("cpu"))
        self.register_buffer("betas", betas, persistent=False)
        self.register_buffer("alphas_cumprod", alphas_cumprod, persistent=False)

    def _closed_form(self, device: torch.device) -> tuple[Tensor, Tensor]:
        """Compute (betas, alphas_cumprod) in float64 on CPU, then move them to ``device``."""
        T = self.num_timesteps
        f64 = torch.float64
        if self.kind == "cosine":
            s = self.cosine_s
            x = torch.linspace(0, T, T + 1, dtype=f64)
            f = torch.cos((x / T + s) / (1 + s) * (math.pi / 2)) ** 2
            f = f / f[0]
            betas = (1 - f[1:] / f[:-1]).clamp(0.0, self.max_beta)
        else:
            scale = _DDPM_T / T  # keeps the total noise comparable whatever T is
            betas = torch.linspace(self.beta_start * scale, self.beta_end * scale, T, dtype=f64)
            betas = betas.clamp(max=self.max_beta)
        # As the official code: alpha bar is recomputed from the clipped betas.
        alphas_cumprod = torch.cumprod(1 - betas, dim=0)
        return betas.to(device), alphas_cumprod.to(device)

    def _apply(self, fn, *args, **kwargs):  # type: ignore[override]
        # Let the parent move/cast, then rebuild in float64 on the new device: in fp16,
        # 1 - alpha_bar near t = 0 and alpha_bar near T round to 0. Rebuilt on every call, not
        # only on a dtype change, because ``to_empty`` keeps the dtype but not the values.
        out = super()._apply(fn, *args, **kwargs)
        self.betas, self.alphas_cumprod = self._closed_form(self.betas.device)
        return out

    def alpha_bar(self, t: Tensor) -> Tensor:
        """Alpha bar at integer timesteps; ``t = -1`` (the clean end) gives exactly 1.

        Args:
            t: timesteps, (B,) int64, in [-1, T).

        Returns:
            alpha bar, (B,) float64, on ``t``'s device.
        """
        if not isinstance(t, Tensor):
            raise TypeError(f"t: expected an int64 tensor (B,), got {type(t).__name__}")
        check_tensor("t", t, (None,) * t.dim(), dtype=torch.int64)
        T = self.num_timesteps
        # a data-dependent check: skipped while torch.export/compile trace (is_tracing)
        if not is_tracing() and t.numel() and (int(t.min()) < -1 or int(t.max()) >= T):
            raise ValueError(
                f"t: timesteps must lie in [-1, {T}), got [{int(t.min())}, {int(t.max())}]"
            )
        table = self.alphas_cumprod.to(t.device)
        ab = table[t.clamp(min=0)]
        return torch.where(t < 0, torch.ones_like(ab), ab)

    def extra_repr(self) -> str:
        return f"kind={self.kind!r}, num_timesteps={self.num_timesteps}"


@functools.cache
def _default_schedule() -> NoiseSchedule:
    """The schedule ``q_sample`` uses when given none: cosine, T = 1000 (built once)."""
    return NoiseSchedule("cosine", 1000)


# ----- noise models ------------------------------------------------------------------------------
def rigid_noise(eps: Tensor, rigid_eta: float = 1.5) -> Tensor:
    """Diff-Reg's rigid noise map f(eps) = (|eps| mod 1) sign(eps) eta, values in (-eta, eta).

    Args:
        eps: standard normal sample, any shape.
        rigid_eta: the scale eta.

    Returns:
        f(eps), same shape and dtype. sign(0) = 0, so eps = 0 maps to 0 (no NaN).
    """
    return torch.fmod(eps.abs(), 1.0) * torch.sign(eps) * rigid_eta


def sample_noise(
    shape: Union[int, Sequence[int], torch.Size],
    noise_model: str = "gaussian",
    *,
    generator: Optional[torch.Generator] = None,
    device: Optional[Union[torch.device, str]] = None,
    dtype: Optional[torch.dtype] = None,
    rigid_eta: float = 1.5,
) -> Tensor:
    """Draw noise of a noise model.

    Args:
        shape: the output shape, e.g. (B, M, N) (an int for 1-D).
        noise_model: "gaussian" (standard normal) or "rigid" (``rigid_noise`` of a standard normal).
        generator: random generator; the global RNG is used (and advanced) when None. It may live
            on another device than ``device``: the draw happens on the generator's device.
        device: output device; default: the generator's device, else torch's default device.
        dtype: output floating dtype; default torch's default dtype. fp16/bf16 are drawn in fp32
            and cast, so the rigid map is computed accurately.
        rigid_eta: eta of the rigid model, > 0.

    Returns:
        noise, ``shape``, on ``device`` with ``dtype``.
    """
    if noise_model not in NOISE_MODELS:
        raise ValueError(
            f"noise_model: unknown noise model {noise_model!r}; expected one of {NOISE_MODELS}"
        )
    if not (isinstance(rigid_eta, (int, float)) and math.isfinite(rigid_eta) and rigid_eta > 0):
        raise ValueError(f"rigid_eta: expected a finite value > 0, got {rigid_eta!r}")
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if not dtype.is_floating_point:
        raise ValueError(f"dtype: expected a floating point dtype, got {dtype}")
    draw_dtype = dtype if dtype in (torch.float32, torch.float64) else torch.float32
    draw_device = generator.device if generator is not None else device
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    eps = torch.randn(shape, generator=generator, device=draw_device, dtype=draw_dtype)
    if noise_model == "rigid":
        eps = rigid_noise(eps, rigid_eta)
    target = device if device is not None else eps.device
    return eps.to(device=target, dtype=dtype)


# ----- forward process ---------------------------------------------------------------------------
class QSample(NamedTuple):
    """``x_t`` the noised matrix, same shape as x0; ``noise`` the noise that was used."""

    x_t: Tensor
    noise: Tensor


def q_sample(
    x0: Tensor,
    t: Tensor,
    noise_model: str = "gaussian",
    *,
    schedule: Optional[NoiseSchedule] = None,
    noise: Optional[Tensor] = None,
    generator: Optional[torch.Generator] = None,
    rigid_eta: float = 1.5,
    in_place: bool = False,
) -> QSample:
    """Forward diffusion ``x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise``, one t per item.

    Args:
        x0: clean matrix, (B, ...) floating, e.g. (B, M, N). Not modified.
        t: timesteps, (B,) int64 in [0, T), on ``x0``'s device.
        noise_model: "gaussian" or "rigid"; used when ``noise`` is None.
        schedule: the schedule; None uses a cached cosine schedule with T = 1000.
        noise: noise to use as is, same shape as ``x0``; drawn when None.
        generator: random generator for the noise (the global RNG is untouched when given).
        rigid_eta: eta of the rigid noise model.
        in_place: build ``x_t`` in the memory of the noise it draws (one full-size temporary
            instead of three; bitwise the same ``x_t``); the returned ``noise`` is then that
            memory, i.e. ``x_t`` itself. Only with ``noise=None`` and without autograd.

    Returns:
        QSample(x_t, noise), both shaped like ``x0`` with ``x0``'s dtype (``noise`` as given).
    """
    if noise_model not in NOISE_MODELS:
        raise ValueError(
            f"noise_model: unknown noise model {noise_model!r}; expected one of {NOISE_MODELS}"
        )
    if not isinstance(x0, Tensor) or x0.dim() < 1:
        got = tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__
        raise ValueError(f"x0: expected a floating tensor of shape (B, ...), got {got}")
    check_tensor("x0", x0, (None,) * x0.dim(), floating=True)
    B = x0.shape[0]
    schedule = _default_schedule() if schedule is None else schedule
    T = schedule.num_timesteps
    check_tensor("t", t, (B,), dtype=torch.int64)
    if t.device != x0.device:
        raise ValueError(f"t: expected device {x0.device} (that of x0), got {t.device}")
    if not is_tracing() and t.numel() and (int(t.min()) < 0 or int(t.max()) >= T):
        raise ValueError(f"t: timesteps must lie in [0, {T}), got [{int(t.min())}, {int(t.max())}]")
    if in_place and noise is not None:
        raise ValueError("q_sample: in_place=True draws the noise itself; pass noise=None")
    if noise is None:
        noise = sample_noise(
            x0.shape, noise_model, generator=generator, device=x0.device, dtype=x0.dtype,
            rigid_eta=rigid_eta,
        )  # fmt: skip
    else:
        check_tensor("noise", noise, tuple(x0.shape), floating=True)
        if noise.device != x0.device:
            raise ValueError(f"noise: expected device {x0.device} (that of x0), got {noise.device}")
    ab = schedule.alpha_bar(t)  # float64 (B,)
    view = (B,) + (1,) * (x0.dim() - 1)
    c0 = ab.sqrt().to(x0.dtype).view(view)
    c1 = (1 - ab).sqrt().to(x0.dtype).view(view)
    if in_place:  # (c1 noise) + (c0 x0): the same products and sum, in the noise's memory
        x_t = noise.mul_(c1).add_(c0 * x0)
        return QSample(x_t, x_t)
    x_t = c0 * x0 + c1 * noise.to(x0.dtype)
    return QSample(x_t, noise)


# ----- reverse process ---------------------------------------------------------------------------
class StepOutput(NamedTuple):
    """``prev_sample`` the sample at the previous (less noisy) timestep; ``x0_pred`` as given."""

    prev_sample: Tensor
    x0_pred: Tensor


def _round_half_even(num: int, den: int) -> int:
    """round(num / den) for integers, ties to even (as numpy), without float error."""
    q, r = divmod(num, den)
    if 2 * r > den or (2 * r == den and q % 2):
        q += 1
    return q


class DDIMSampler:
    """DDIM (eta = 0) / DDPM ancestral (eta = 1) sampling for x0-predicting denoisers.

    Usage::

        sampler = DDIMSampler(schedule)
        sampler.set_timesteps(4)
        x = sample_noise(shape)
        for i, t in enumerate(sampler.timesteps):
            x = sampler.step(model(x, t), i, x).prev_sample

    Args:
        schedule: the noise schedule the denoiser was trained with.
    """

    def __init__(self, schedule: NoiseSchedule) -> None:
        if not isinstance(schedule, NoiseSchedule):
            raise TypeError(f"schedule: expected a NoiseSchedule, got {type(schedule).__name__}")
        self.schedule = schedule
        self.num_timesteps = schedule.num_timesteps
        self.num_inference_steps: Optional[int] = None
        self.spacing: Optional[str] = None
        self.timesteps: Optional[Tensor] = None
        self.prev_timesteps: Optional[Tensor] = None
        self._alpha: list[float] = []
        self._alpha_prev: list[float] = []
        self._prev: list[int] = []  # prev_timesteps as ints: read without a tensor (export)

    def set_timesteps(
        self, num_steps: int, spacing: str = "trailing", start_t: Optional[int] = None
    ) -> Tensor:
        """Choose the S timesteps to visit, descending from ``start_t``.

        Args:
            num_steps: S >= 1.
            spacing: "trailing" (t_k = round((start + 1)(1 - k / S)) - 1), "quadratic"
                (t_k = round((start + 1)(1 - k / S)^2) - 1: DDIM's quadratic sequence, most
                steps at low t, where a noised estimate still says which entries match),
                "linspace" (round(linspace(start, 0, S))), all ending at the clean end
                (prev = -1), or
                "diffreg" (the official code: int(linspace(0, start, S + 1)) reversed, pairs of
                neighbours, so the last step goes to t = 0, not to the clean end).
            start_t: the first timestep, in [0, T); default T - 1. Warm starts use an
                intermediate value.

        Returns:
            timesteps, (S,) int64, descending; also stored as ``self.timesteps`` with the
            matching ``self.prev_timesteps`` (S,).
        """
        T = self.num_timesteps
        if isinstance(num_steps, bool) or not isinstance(num_steps, int):
            raise TypeError(f"num_steps: expected an int, got {type(num_steps).__name__}")
        if num_steps < 1:
            raise ValueError(f"num_steps: expected >= 1, got {num_steps}")
        if spacing not in SPACINGS:
            raise ValueError(f"spacing: unknown spacing {spacing!r}; expected one of {SPACINGS}")
        start = T - 1 if start_t is None else start_t
        if isinstance(start, bool) or not isinstance(start, int):
            raise TypeError(f"start_t: expected an int or None, got {type(start).__name__}")
        if not 0 <= start < T:
            raise ValueError(f"start_t: expected a value in [0, {T}), got {start}")
        S = num_steps
        if spacing in ("trailing", "quadratic", "linspace") and S > start + 1:
            raise ValueError(
                f"num_steps: {S} steps need {S} distinct timesteps in [0, {start}]; "
                f"use num_steps <= start_t + 1 = {start + 1}"
            )
        if spacing == "trailing":
            steps = [_round_half_even((start + 1) * (S - k), S) - 1 for k in range(S)]
            prev = steps[1:] + [-1]
        elif spacing == "quadratic":
            steps = [_round_half_even((start + 1) * (S - k) ** 2, S * S) - 1 for k in range(S)]
            if len(set(steps)) < S or steps[-1] < 0:
                raise ValueError(
                    f"num_steps: {S} quadratic steps from t = {start} would repeat timesteps; "
                    "use fewer steps or spacing='trailing'"
                )
            prev = steps[1:] + [-1]
        elif spacing == "linspace":
            if S == 1:
                steps = [start]
            else:
                steps = [_round_half_even(start * (S - 1 - k), S - 1) for k in range(S)]
            prev = steps[1:] + [-1]
        else:
            # The official code's float32 linspace truncated to int; kept bit-for-bit.
            times = torch.linspace(0, start, S + 1, dtype=torch.float32).to(torch.int64).tolist()
            times = times[::-1]
            steps, prev = times[:-1], times[1:]
        self.num_inference_steps = S
        self.spacing = spacing
        self.timesteps = torch.tensor(steps, dtype=torch.int64)
        self.prev_timesteps = torch.tensor(prev, dtype=torch.int64)
        table = self.schedule.alphas_cumprod.detach().to("cpu", torch.float64)
        self._alpha = [float(table[s]) for s in steps]
        self._alpha_prev = [1.0 if p < 0 else float(table[p]) for p in prev]
        self._prev = [int(p) for p in prev]
        return self.timesteps

    def _check_index(self, index: int) -> None:
        if self.timesteps is None:
            raise RuntimeError("DDIMSampler: call set_timesteps(num_steps) before step()")
        if isinstance(index, Tensor) and index.numel() == 1 and not index.is_floating_point():
            index = int(index)
        if isinstance(index, bool) or not isinstance(index, int):
            raise TypeError(f"index: expected an int, got {type(index).__name__}")
        S = len(self._alpha)
        if not 0 <= index < S:
            raise ValueError(f"index: expected a step index in [0, {S}), got {index}")

    def coefficients(self, index: int, eta: float = 0.0) -> tuple[float, float, float]:
        """Coefficients of step ``index``: prev = c_x0 * x0_pred + c_xt * x_t + sigma * z.

        With a = ab(t), a' = ab(prev), eps_pred = (x_t - sqrt(a) x0) / sqrt(1 - a),
        sigma = eta sqrt((1 - a') / (1 - a) (1 - a / a')) and
        prev = sqrt(a') x0 + sqrt(1 - a' - sigma^2) eps_pred + sigma z.

        Args:
            index: the step index in [0, S).
            eta: 0 = deterministic DDIM, 1 = DDPM posterior variance; >= 0.

        Returns:
            (c_x0, c_xt, sigma), Python floats (float64).
        """
        self._check_index(index)
        index = int(index)
        if not (math.isfinite(eta) and eta >= 0):
            raise ValueError(f"eta: expected a finite value >= 0, got {eta}")
        a, a_prev = self._alpha[index], self._alpha_prev[index]
        sigma = eta * math.sqrt(max((1 - a_prev) / (1 - a) * (1 - a / a_prev), 0.0))
        # eta > 1 can ask for more variance than there is; clamp the direction term at 0.
        c_dir = math.sqrt(max(1 - a_prev - sigma**2, 0.0))
        c_xt = c_dir / math.sqrt(1 - a)
        c_x0 = math.sqrt(a_prev) - c_xt * math.sqrt(a)
        return c_x0, c_xt, sigma

    def step(
        self,
        x0_pred: Tensor,
        index: int,
        x_t: Tensor,
        *,
        eta: float = 0.0,
        generator: Optional[torch.Generator] = None,
        variance_noise: Optional[Tensor] = None,
        in_place: bool = False,
        noise_model: str = "gaussian",
        rigid_eta: float = 1.5,
    ) -> StepOutput:
        """One reverse step from ``timesteps[index]`` to ``prev_timesteps[index]``.

        Args:
            x0_pred: the denoiser's estimate of the clean matrix, e.g. (B, M, N).
            index: the step index in [0, S).
            x_t: the current sample, same shape as ``x0_pred``.
            eta: 0 = deterministic DDIM, 1 = ancestral DDPM.
            generator: random generator for z (used only when sigma > 0); it may live on another
                device than ``x_t``.
            variance_noise: z to use instead of drawing it, same shape as ``x_t``; zeros give the
                official code's update (its noise term is commented out).
            in_place: write ``prev_sample`` into ``x_t``'s memory (``x_t`` is overwritten and
                returned) instead of allocating: two fewer full-size temporaries. Bitwise equal
                to the out-of-place step (the same operations in the same order). For a sampling
                loop that owns ``x_t``; not for a tensor that autograd needs.
            noise_model, rigid_eta: the model z is drawn from (with sigma > 0 and no
                ``variance_noise``): the one the denoiser was trained with, so that the
                re-noised sample looks like the training inputs.

        Returns:
            StepOutput(prev_sample, x0_pred), in ``x_t``'s dtype. When the step ends at the clean
            end (prev = -1), ``prev_sample`` equals ``x0_pred`` bitwise.
        """
        self._check_index(index)
        index = int(index)
        if not isinstance(x_t, Tensor):
            raise TypeError(f"x_t: expected a floating tensor, got {type(x_t).__name__}")
        check_tensor("x_t", x_t, (None,) * x_t.dim(), floating=True)
        check_tensor("x0_pred", x0_pred, tuple(x_t.shape), floating=True)
        if x0_pred.device != x_t.device:
            raise ValueError(
                f"x0_pred: expected device {x_t.device} (that of x_t), got {x0_pred.device}"
            )
        if variance_noise is not None:
            check_tensor("variance_noise", variance_noise, tuple(x_t.shape), floating=True)
            if variance_noise.device != x_t.device:
                raise ValueError(
                    f"variance_noise: expected device {x_t.device} (that of x_t), "
                    f"got {variance_noise.device}"
                )
        c_x0, c_xt, sigma = self.coefficients(index, eta)
        x0 = x0_pred.to(x_t.dtype)
        if self._prev[index] < 0:
            # At the clean end the sample is the estimate itself; no arithmetic, so bitwise.
            return StepOutput(x_t.copy_(x0) if in_place else x0.clone(), x0_pred)
        # c_xt x_t + c_x0 x0 as one scaled add (no full-size temporary for c_x0 x0); the same
        # operations in place and out of place, so both round alike.
        if in_place:
            prev = x_t.mul_(c_xt).add_(x0, alpha=c_x0)
        else:
            prev = torch.add(x_t * c_xt, x0, alpha=c_x0)
        if sigma > 0:
            if variance_noise is None:
                z = sample_noise(
                    x_t.shape, noise_model, generator=generator, device=x_t.device,
                    dtype=x_t.dtype, rigid_eta=rigid_eta,
                )  # fmt: skip
                z = z.mul_(sigma) if in_place else sigma * z  # a fresh draw: ours to scale
            else:
                z = sigma * variance_noise.to(x_t.dtype)
            prev = prev.add_(z) if in_place else prev + z
        return StepOutput(prev, x0_pred)
