"""Tensor-only entry points of a denoiser for ``torch.export``, ONNX and ``torch.compile``.

A :class:`~diffreg_plugin.denoiser.MatchingMatrixDenoiser` takes a :class:`MatchingCondition`, a
frozen dataclass that export formats cannot carry. The modules here take plain tensors instead and
build the condition inside, so the traced program is exactly the eager one:

- :class:`DenoiseStep`: one denoise step, ``(x_t, t, feats0, feats1, mask0, mask1[, pos0, pos1,
  prior]) -> matrix (B, M, N)``, the same as ``head(x_t, t, cond).matrix``;
- :class:`UnrolledSampler`: ``num_steps`` steps of the head's chain (eta = 0) with timesteps fixed
  at construction (the :class:`~diffreg_plugin.sampling.ReverseChain` that ``sample`` runs),
  from given noise (and, for a warm start, a given initial matrix); the same as
  ``head.sample(cond, num_steps, generator=g)`` when the noise is drawn from ``g`` with
  :meth:`UnrolledSampler.noise_inputs`.

:func:`export_denoise_step` / :func:`export_sampler` run ``torch.export.export`` with dynamic
B, M and N (``torch.export.Dim``); :func:`export_onnx` writes an ONNX file (needs the ``onnx``
extra: ``onnx``, ``onnxscript``; ``onnxruntime`` to run it).

Data-dependent checks: input validation that reads tensor values on the host (finite-value
checks, the timestep range, the all-keys-valid fast path of attention, Procrustes' value checks)
is skipped while ``torch.export`` / ``torch.compile`` trace (``torch.compiler.is_compiling()``,
see ``diffreg_plugin._checks.is_tracing``); eager calls run every check as before. A traced
program therefore does not raise on NaN inputs or out-of-range timesteps: validate upstream.

Limitations: ONNX has no SVD operator, so heads whose embedding runs a Procrustes fit
(``rigid3d``) export with ``torch.export`` but not to ONNX. ``cond.extras`` can only be static
(Python values given at construction, e.g. grid sizes); heads that need tensor extras (2D-3D
intrinsics) are not covered. ``eta > 0`` sampling (random steps) is not unrolled.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence, Union

import torch
from torch import Tensor, nn

from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.denoiser import MatchingMatrixDenoiser
from diffreg_plugin.sampling import ReverseChain

__all__ = [
    "DenoiseStep",
    "UnrolledSampler",
    "dynamic_shapes",
    "example_inputs",
    "export_denoise_step",
    "export_onnx",
    "export_sampler",
]

# the argument names of the two modules and the dims (B, M, N) each of their axes carries
_AXES = {
    "x_t": ("B", "M", "N"),
    "noise": ("B", "M", "N"),
    "init": ("B", "M", "N"),
    "step_noise": (None, "B", "M", "N"),
    "t": ("B",),
    "feats0": ("B", "M"),
    "feats1": ("B", "N"),
    "mask0": ("B", "M"),
    "mask1": ("B", "N"),
    "pos0": ("B", "M"),
    "pos1": ("B", "N"),
    "prior": ("B", "M", "N"),
}


def _check_head(head: Any) -> MatchingMatrixDenoiser:
    if not isinstance(head, MatchingMatrixDenoiser):
        raise TypeError(f"head: expected a MatchingMatrixDenoiser, got {type(head).__name__}")
    return head


class DenoiseStep(nn.Module):
    """One denoise step of ``head`` with a tensor-only signature (for export and compile).

    Args:
        head: the denoiser; registered as the submodule ``head`` (its weights are shared, not
            copied).
        extras: static ``cond.extras`` (Python values, e.g. ``{"hw0_c": (8, 8)}``), or None.
        return_logits: also return the logits (B, M, N).
    """

    def __init__(
        self,
        head: MatchingMatrixDenoiser,
        *,
        extras: Optional[Mapping[str, Any]] = None,
        return_logits: bool = False,
    ) -> None:
        super().__init__()
        self.head = _check_head(head)
        self.extras = dict(extras or {})
        self.return_logits = bool(return_logits)

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        feats0: Tensor,
        feats1: Tensor,
        mask0: Tensor,
        mask1: Tensor,
        pos0: Optional[Tensor] = None,
        pos1: Optional[Tensor] = None,
        prior: Optional[Tensor] = None,
    ) -> Union[Tensor, tuple[Tensor, Tensor]]:
        """``head(x_t, t, cond)`` with ``cond = MatchingCondition(feats0, ..., prior)``.

        Args:
            x_t: noisy matrix, (B, M, N). t: timesteps, (B,) int64.
            feats0: (B, M, C0). feats1: (B, N, C1). mask0: (B, M) bool. mask1: (B, N) bool.
            pos0: (B, M, D) or None. pos1: (B, N, D) or None.
            prior: the host's matrix (B, M, N), for heads with ``needs_prior``; else None.

        Returns:
            matrix (B, M, N), or (matrix, logits) with ``return_logits``.
        """
        cond = MatchingCondition(
            feats0, feats1, mask0, mask1, pos0=pos0, pos1=pos1, prior=prior, extras=self.extras
        )
        out = self.head(x_t, t, cond)
        return (out.matrix, out.logits) if self.return_logits else out.matrix


class UnrolledSampler(nn.Module):
    """``num_steps`` steps of ``head``'s reverse chain with fixed timesteps (eta = 0).

    The chain is :class:`~diffreg_plugin.sampling.ReverseChain`, the one ``head.sample(cond,
    num_steps, spacing=..., start_t=..., x0_update=..., renoise=...)`` runs; the loop is
    unrolled when traced. Without ``warm_start`` sampling starts from ``noise`` at ``start_t``
    (default T - 1). With ``warm_start`` the forward also takes ``init`` (B, M, N), the host's
    matrix, noised to ``start_t`` (default ``config.warm_start_t``) with ``noise``, as
    ``head.sample(cond, num_steps, init=init)`` does. With ``renoise="fresh"`` every step but
    the last re-noises its estimate with a slice of ``step_noise`` (R, B, M, N), R =
    :attr:`renoise_steps`: an exported graph draws no random numbers, so the noise is an input
    (:meth:`noise_inputs` draws what ``head.sample`` draws from a generator).

    Args:
        head: the denoiser (shared, not copied).
        num_steps: S >= 1.
        spacing: timestep spacing; default ``head.config.spacing``.
        start_t: the first timestep (see above).
        warm_start: take an ``init`` matrix.
        extras: static ``cond.extras``, as for :class:`DenoiseStep`.
        x0_update, renoise: the chain's update; default the head's config.
    """

    def __init__(
        self,
        head: MatchingMatrixDenoiser,
        num_steps: int = 4,
        *,
        spacing: Optional[str] = None,
        start_t: Optional[int] = None,
        warm_start: bool = False,
        extras: Optional[Mapping[str, Any]] = None,
        x0_update: Optional[str] = None,
        renoise: Optional[str] = None,
    ) -> None:
        super().__init__()
        self.head = _check_head(head)
        self.extras = dict(extras or {})
        self.warm_start = bool(warm_start)
        # a plain attribute (no buffers): Python constants that the traced graph inlines
        self.chain = ReverseChain(
            head, num_steps, spacing=spacing, start_t=start_t, warm_start=self.warm_start,
            x0_update=x0_update, renoise=renoise,
        )  # fmt: skip
        self.timesteps: tuple[int, ...] = self.chain.timesteps
        self.renoise_steps: int = self.chain.renoise_steps

    def initial_noise(
        self,
        shape: Sequence[int],
        *,
        generator: Optional[torch.Generator] = None,
        device: Optional[Union[torch.device, str]] = None,
        dtype: Optional[torch.dtype] = None,
    ) -> Tensor:
        """The noise ``head.sample`` draws first with ``generator``: (B, M, N)."""
        return self.chain.draw(shape, generator=generator, device=device, dtype=dtype)

    def noise_inputs(
        self,
        shape: Sequence[int],
        *,
        generator: Optional[torch.Generator] = None,
        device: Optional[Union[torch.device, str]] = None,
        dtype: Optional[torch.dtype] = None,
    ) -> dict:
        """``{"noise": (B, M, N)}`` plus, with fresh re-noising, ``"step_noise"`` (R, B, M,
        N): the draws ``head.sample`` makes from ``generator``, in its order."""
        draws = [
            self.initial_noise(shape, generator=generator, device=device, dtype=dtype)
            for _ in range(1 + self.renoise_steps)
        ]
        out = {"noise": draws[0]}
        if self.renoise_steps:
            out["step_noise"] = torch.stack(draws[1:])
        return out

    def forward(
        self,
        noise: Tensor,
        feats0: Tensor,
        feats1: Tensor,
        mask0: Tensor,
        mask1: Tensor,
        pos0: Optional[Tensor] = None,
        pos1: Optional[Tensor] = None,
        init: Optional[Tensor] = None,
        step_noise: Optional[Tensor] = None,
        prior: Optional[Tensor] = None,
    ) -> Tensor:
        """The sampled matrix (B, M, N): the last step's E0 estimate.

        Args:
            noise: initial noise (B, M, N) (see :meth:`noise_inputs`).
            feats0, feats1, mask0, mask1, pos0, pos1, prior: the condition, as for
                :class:`DenoiseStep`.
            init: the warm-start matrix (B, M, N); required with ``warm_start``, else None.
            step_noise: (R, B, M, N) with R = :attr:`renoise_steps` > 0, else None.
        """
        if (init is not None) != self.warm_start:
            raise ValueError(
                "init: expected a (B, M, N) matrix with warm_start=True and None without"
            )
        if (step_noise is not None) != (self.renoise_steps > 0):
            raise ValueError(
                f"step_noise: expected ({self.renoise_steps}, B, M, N) noise with fresh "
                "re-noising and None without (see noise_inputs)"
            )
        cond = MatchingCondition(
            feats0, feats1, mask0, mask1, pos0=pos0, pos1=pos1, prior=prior, extras=self.extras
        )
        estimate, _ = self.chain.run(self.head, cond, init=init, noise=noise, step_noise=step_noise)
        return estimate


# ----- export helpers ---------------------------------------------------------------------------
def example_inputs(
    head: MatchingMatrixDenoiser,
    batch: int = 2,
    rows: int = 6,
    cols: int = 5,
    *,
    positions: Optional[bool] = None,
    sampler: bool = False,
    warm_start: bool = False,
    renoise_steps: int = 0,
    generator: Optional[torch.Generator] = None,
) -> dict:
    """Random example inputs (keyword dict) for :class:`DenoiseStep` or :class:`UnrolledSampler`.

    Args:
        head: the denoiser (its ``feature_dims`` set the feature widths; 16 where None).
        batch, rows, cols: B, M, N (use >= 2 for a dynamic export: 0 and 1 are specialised).
        positions: include pos0/pos1 (3D); default: whether the head's embedding needs them
            (heads whose class name contains "3D").
        sampler: inputs of :class:`UnrolledSampler` (``noise``) instead of ``x_t``, ``t``.
        warm_start: also ``init`` (with ``sampler``).
        renoise_steps: R > 0 adds ``step_noise`` (R, B, M, N) (with ``sampler``; see
            :attr:`UnrolledSampler.renoise_steps`).
        generator: random generator.
    """
    g = generator
    B, M, N = batch, rows, cols
    c0, c1 = (16 if c is None else c for c in head.feature_dims)
    if positions is None:
        positions = "3d" in type(head).__name__.lower()
    device = next(head.parameters()).device
    dtype = next(head.parameters()).dtype

    def randn(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype).to(device)

    mask0 = torch.ones(B, M, dtype=torch.bool, device=device)
    mask1 = torch.ones(B, N, dtype=torch.bool, device=device)
    if B > 1 and M > 2:
        mask0[-1, -1] = False  # one padded row: the masked path is traced too
    inputs: dict = {}
    if sampler:
        inputs["noise"] = randn(B, M, N)
    else:
        inputs["x_t"] = randn(B, M, N)
        T = head.config.num_timesteps
        inputs["t"] = torch.randint(0, T, (B,), generator=g).to(device)
    inputs.update(feats0=randn(B, M, c0), feats1=randn(B, N, c1), mask0=mask0, mask1=mask1)
    if positions:
        inputs.update(pos0=randn(B, M, 3), pos1=randn(B, N, 3))
    if head.needs_prior:
        inputs["prior"] = torch.rand(B, M, N, generator=g, dtype=dtype).to(device)
    if sampler and warm_start:
        inputs["init"] = torch.rand(B, M, N, generator=g, dtype=dtype).to(device)
    if sampler and renoise_steps:
        inputs["step_noise"] = randn(renoise_steps, B, M, N)
    return inputs


def dynamic_shapes(
    inputs: Mapping[str, Any], *, min_size: int = 1, max_size: Optional[int] = None
) -> dict:
    """The ``dynamic_shapes`` spec of ``torch.export`` for keyword ``inputs``: B, M, N dynamic.

    Args:
        inputs: the keyword inputs of :class:`DenoiseStep` / :class:`UnrolledSampler`.
        min_size, max_size: the range of every dynamic dim.
    """
    from torch.export import Dim

    dims = {name: Dim(name, min=min_size, max=max_size) for name in ("B", "M", "N")}
    spec = {}
    for name, value in inputs.items():
        if name not in _AXES:
            raise ValueError(f"inputs: unknown argument {name!r}; expected some of {list(_AXES)}")
        axes = _AXES[name]
        spec[name] = (
            None if value is None else {i: dims[a] for i, a in enumerate(axes) if a is not None}
        )
    return spec


def _export(module: nn.Module, inputs: Mapping[str, Any], dynamic: bool, strict: bool):
    spec = dynamic_shapes(inputs) if dynamic else None
    with torch.no_grad():  # an inference graph: no autograd nodes for the parameters
        return torch.export.export(
            module, (), kwargs=dict(inputs), dynamic_shapes=spec, strict=strict
        )


def export_denoise_step(
    head: MatchingMatrixDenoiser,
    inputs: Optional[Mapping[str, Any]] = None,
    *,
    dynamic: bool = True,
    strict: bool = False,
    extras: Optional[Mapping[str, Any]] = None,
) -> torch.export.ExportedProgram:
    """``torch.export.export`` of :class:`DenoiseStep` (eval mode; B, M, N dynamic).

    Args:
        head: the denoiser; put it in eval mode first (dropout would be traced as is).
        inputs: keyword example inputs (default :func:`example_inputs`).
        dynamic: dynamic B, M, N (else the example's sizes are fixed).
        strict: torch.export's strict (TorchDynamo) mode.
        extras: static ``cond.extras``.

    Returns:
        The ExportedProgram; call it as ``program.module()(**inputs)``.
    """
    inputs = example_inputs(head) if inputs is None else inputs
    return _export(DenoiseStep(head, extras=extras), inputs, dynamic, strict)


def export_sampler(
    head: MatchingMatrixDenoiser,
    num_steps: int = 4,
    inputs: Optional[Mapping[str, Any]] = None,
    *,
    dynamic: bool = True,
    strict: bool = False,
    **sampler_options: Any,
) -> torch.export.ExportedProgram:
    """``torch.export.export`` of :class:`UnrolledSampler` (``num_steps`` fixed, B, M, N dynamic).

    Args:
        head: the denoiser, in eval mode.
        num_steps: S.
        inputs: keyword example inputs (default :func:`example_inputs` with ``sampler=True``).
        dynamic, strict: as for :func:`export_denoise_step`.
        **sampler_options: spacing, start_t, warm_start, extras, x0_update, renoise of
            :class:`UnrolledSampler`.
    """
    module = UnrolledSampler(head, num_steps, **sampler_options)
    if inputs is None:
        inputs = example_inputs(
            head, sampler=True, warm_start=module.warm_start, renoise_steps=module.renoise_steps
        )
    return _export(module, inputs, dynamic, strict)


def export_onnx(
    module: nn.Module,
    inputs: Mapping[str, Any],
    path: Union[str, Any],
    *,
    dynamic: bool = True,
    opset_version: Optional[int] = None,
) -> Any:
    """Write ``module`` (a :class:`DenoiseStep` or :class:`UnrolledSampler`) as ONNX.

    Uses ``torch.onnx.export(..., dynamo=True)`` (the torch.export-based exporter; needs the
    ``onnx`` and ``onnxscript`` packages: the ``onnx`` extra). Boolean masks stay bool inputs.

    Args:
        module: the tensor-only module, in eval mode.
        inputs: keyword example inputs; their order is the ONNX graph's input order.
        path: the output file.
        dynamic: dynamic B, M, N.
        opset_version: ONNX opset (default: the exporter's).

    Returns:
        The ``torch.onnx.ONNXProgram``.
    """
    names = [name for name, value in inputs.items() if value is not None]
    spec = dynamic_shapes(inputs) if dynamic else None
    options = {} if opset_version is None else {"opset_version": opset_version}
    with torch.no_grad():
        return torch.onnx.export(
            module,
            (),
            str(path),
            kwargs=dict(inputs),
            dynamic_shapes=spec,
            dynamo=True,
            input_names=names,
            output_names=["matrix"],
            verbose=False,
            **options,
        )
