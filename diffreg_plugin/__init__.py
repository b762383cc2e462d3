"""diffreg_plugin: Diff-Reg denoising heads (diffusion over matching matrices) for matchers.

The public API is re-exported here; see README.md for a tour and docs/ARCHITECTURE.md for the map.
Importing the package loads torch only: no optional package (open3d, ...), nothing from the
network.
"""

from diffreg_plugin import metrics
from diffreg_plugin.api import (
    DenoiseOutput,
    DenoiserConfig,
    LossOutput,
    MatchingCondition,
    MatchingMatrixDenoiser,
    SampleOutput,
    Tokens,
    Views,
    create_denoiser,
)
from diffreg_plugin.diffusion import DDIMSampler, NoiseSchedule, q_sample, sample_noise
from diffreg_plugin.geometry import (
    Matches,
    ProcrustesResult,
    apply_transform,
    extract_matches,
    mutual_max_mask,
    weighted_procrustes,
)
from diffreg_plugin.losses import focal_loss, matchability_loss, nll_loss
from diffreg_plugin.projections import dual_softmax, sinkhorn, softmax
from diffreg_plugin.registry import (
    ADAPTERS,
    DENOISERS,
    EMBEDDINGS,
    LOSSES,
    PROJECTIONS,
    SCORERS,
    PluginError,
    Registry,
    list_plugins,
)
from diffreg_plugin.wrap import (
    WrapState,
    add_diffusion_loss,
    clip_grad_norm_,
    get_state,
    is_wrapped,
    pop_diffusion_loss,
    unwrap,
    wrap,
)

__version__ = "0.1.0"

__all__ = [
    "ADAPTERS",
    "DDIMSampler",
    "DENOISERS",
    "DenoiseOutput",
    "DenoiserConfig",
    "EMBEDDINGS",
    "LOSSES",
    "LossOutput",
    "Matches",
    "MatchingCondition",
    "MatchingMatrixDenoiser",
    "NoiseSchedule",
    "PROJECTIONS",
    "PluginError",
    "SCORERS",
    "ProcrustesResult",
    "Registry",
    "SampleOutput",
    "Tokens",
    "Views",
    "WrapState",
    "add_diffusion_loss",
    "apply_transform",
    "clip_grad_norm_",
    "create_denoiser",
    "dual_softmax",
    "extract_matches",
    "focal_loss",
    "get_state",
    "is_wrapped",
    "list_plugins",
    "matchability_loss",
    "metrics",
    "mutual_max_mask",
    "nll_loss",
    "pop_diffusion_loss",
    "q_sample",
    "sample_noise",
    "sinkhorn",
    "softmax",
    "unwrap",
    "weighted_procrustes",
    "wrap",
]
