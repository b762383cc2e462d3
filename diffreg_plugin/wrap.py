"""Attach a denoising head to an existing host matcher with forward hooks, and detach it again.

``wrap(host, adapter, head)`` registers the head as the submodule ``host.diffreg_head`` (so the
host's optimizer, ``.to()``, ``state_dict``, DDP and Lightning see it) and installs hooks:

- a forward hook on each of the adapter's tap submodules. In training mode (the tapped module's
  ``.training``) it computes the head's diffusion loss from the adapter's condition and ground
  truth and keeps it pending; in evaluation mode it runs ``head.sample`` and, in eval_mode
  "replace", lets the adapter write the refined matrix back where the host's later stages read it;
- a forward hook on the host's loss module that adds ``loss_weight *`` the pending loss to the
  host's loss (or call :func:`add_diffusion_loss` / :func:`pop_diffusion_loss` yourself);
- a forward pre-hook on the host: every host forward starts with no pending loss;
- load_state_dict hooks: a host checkpoint saved before wrapping loads strictly.

No host code is edited and no outer module is added, so checkpoint keys keep their names.
``unwrap(host)`` removes all of it and returns the head.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import sys
from typing import Any, Iterable, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from diffreg_plugin.adapter import Adapter, TapData, resolve_submodule
from diffreg_plugin.condition import MatchingCondition
from diffreg_plugin.registry import ADAPTERS
from diffreg_plugin.sampling import SampleOutput

__all__ = [
    "EVAL_MODES",
    "HEAD_NAME",
    "TRAIN_MODES",
    "WrapState",
    "add_diffusion_loss",
    "clip_grad_norm_",
    "get_state",
    "is_wrapped",
    "pop_diffusion_loss",
    "unwrap",
    "wrap",
]

TRAIN_MODES = ("shadow", "off")
EVAL_MODES = ("replace", "shadow", "off")
HEAD_NAME = "diffreg_head"
_STATE_ATTR = "_diffreg_wrap_state"


@dataclasses.dataclass(eq=False)
class WrapState:
    """Everything :func:`wrap` attached to a host (read it with :func:`get_state`).

    Attributes:
        adapter: the adapter instance.
        head: the denoiser, also registered as ``host.diffreg_head``.
        train_mode, eval_mode: the modes chosen at wrap time.
        num_steps, sample_kwargs: how ``head.sample`` is called at evaluation.
        loss_weight: the factor of the diffusion loss in the host's loss.
        seed: seed of the private generators.
        loss_module_name: the hooked loss module (its name, or its type for an external one).
        loss_module: the hooked loss module itself (kept alive with the host).
        handles: every hook handle; removed by :func:`unwrap`.
        generator: the private generator of the training noise (created on the data's device at
            the first training call, seeded with ``seed``); the host's global RNG is not used.
        pending_loss: the diffusion loss of the latest host forward, not yet added to a loss,
            scalar with autograd graph, or None.
        last_sample: the latest evaluation ``SampleOutput`` (both eval modes).
        last_loss: the latest diffusion loss, detached (for logging).
    """

    adapter: Adapter
    head: nn.Module
    train_mode: str
    eval_mode: str
    num_steps: int
    sample_kwargs: dict
    loss_weight: float
    seed: int
    loss_module_name: Optional[str] = None
    # a strong reference: the hook handle on an external loss module only holds a weak one
    loss_module: Optional[nn.Module] = None
    handles: list = dataclasses.field(default_factory=list)
    generator: Optional[torch.Generator] = None
    pending_loss: Optional[Tensor] = None
    last_sample: Optional[SampleOutput] = None
    last_loss: Optional[Tensor] = None
    # host forwards in progress (a pending loss belongs to one forward); checkpoint-load flags
    _depth: int = 0
    _skip_head_prefix: Optional[str] = None

    def training_generator(self, device: torch.device) -> torch.Generator:
        """The private generator on ``device`` (recreated, seeded with ``seed``, on a new one)."""
        device = torch.device(device)
        if self.generator is None or not _same_device(self.generator.device, device):
            self.generator = torch.Generator(device=device).manual_seed(self.seed)
        return self.generator

    def eval_generator(self, device: torch.device) -> torch.Generator:
        """A fresh generator seeded with ``seed``: the same input gives the same refined matrix."""
        return torch.Generator(device=torch.device(device)).manual_seed(self.seed)

    def __getstate__(self) -> dict:
        # copies (deepcopy for an EMA model, pickling) start without transient tensors
        state = dict(self.__dict__)
        state.update(generator=None, pending_loss=None, last_sample=None, last_loss=None)
        state.update(_depth=0, _skip_head_prefix=None)
        return state

    def __repr__(self) -> str:
        return (
            f"WrapState(adapter={self.adapter!r}, train_mode={self.train_mode!r}, "
            f"eval_mode={self.eval_mode!r}, num_steps={self.num_steps}, "
            f"loss_weight={self.loss_weight}, loss_module={self.loss_module_name!r}, "
            f"hooks={len(self.handles)}, pending={self.pending_loss is not None})"
        )


# ----- public functions ------------------------------------------------------------------------
def wrap(
    host: nn.Module,
    adapter: Union[str, Adapter, type],
    head: nn.Module,
    *,
    loss_module: Union[str, nn.Module, None] = None,
    loss_weight: float = 1.0,
    train_mode: str = "shadow",
    eval_mode: str = "replace",
    num_steps: int = 4,
    sample_kwargs: Optional[dict] = None,
    seed: int = 0,
    **adapter_options: Any,
) -> nn.Module:
    """Attach ``head`` to ``host``; returns ``host``, mutated.

    Wrap the plain model: before ``DistributedDataParallel``, before ``torch.compile``, and
    before building the optimizer (the optimizer must see the head's parameters, which appear in
    ``host.parameters()`` only after wrapping). ``DataParallel`` (threads sharing one wrap
    state) is not supported; use DDP. The pending loss belongs to the latest host forward:
    call the loss module (or :func:`add_diffusion_loss`) before the next forward.

    Args:
        host: the host matcher (an ``nn.Module``, not a DDP/compiled wrapper of one).
        adapter: a registered adapter name (``"generic"``, ...), an :class:`Adapter` instance or
            an Adapter subclass; names and classes are built with ``**adapter_options``.
        head: the denoiser (a ``MatchingMatrixDenoiser``); moved to the device of the host's
            first parameter or buffer and registered as ``host.diffreg_head``.
        loss_module: the host's loss module, a submodule name or an ``nn.Module``; its output
            gets ``loss_weight *`` the diffusion loss through ``adapter.inject_loss``. None: use
            :func:`add_diffusion_loss` or :func:`pop_diffusion_loss` in your loss function.
        loss_weight: weight of the diffusion loss.
        train_mode: "shadow" (host outputs untouched; the diffusion loss is computed with a
            private generator, so the host's random stream is unchanged) or "off".
        eval_mode: "replace" (the refined matrix is written back so later host stages use it),
            "shadow" (host output untouched; the sample is kept in ``get_state(host).last_sample``
            and, depending on the adapter, next to the host's result) or "off".
        num_steps: sampling steps at evaluation.
        sample_kwargs: further ``head.sample`` options (eta, start_t, spacing, generator, ...);
            ``init="prior"`` warm-starts from the adapter's ``cond.prior`` (the host's matrix).
            Without ``generator`` each call uses a fresh generator seeded with ``seed``.
        seed: seed of the private generators.
        **adapter_options: keyword arguments of the adapter's constructor (with a name or class),
            e.g. ``tap="matcher", extract=fn`` for ``"generic"``.

    Returns:
        ``host``.

    Raises:
        TypeError: ``host`` is a DDP/DataParallel or ``torch.compile`` wrapper, or an argument
            has the wrong type.
        ValueError: an invalid mode or option; the adapter's check of the host failed
            (:class:`~diffreg_plugin.adapters.HostCheckError`, a ValueError).
        RuntimeError: the host is already wrapped.

    Nothing is mutated when a check fails.
    """
    _refuse_container(host, "wrap")
    if not isinstance(host, nn.Module):
        raise TypeError(f"host: expected an nn.Module, got {type(host).__name__}")
    _check_choice("train_mode", train_mode, TRAIN_MODES)
    _check_choice("eval_mode", eval_mode, EVAL_MODES)
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
    if isinstance(loss_weight, bool) or not isinstance(loss_weight, (int, float)):
        raise TypeError(f"loss_weight: expected a number, got {type(loss_weight).__name__}")
    if not math.isfinite(loss_weight):
        raise ValueError(f"loss_weight: expected a finite number, got {loss_weight}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
    _check_head(head)
    sample_kwargs = _check_sample_kwargs(head, sample_kwargs)
    if is_wrapped(host):
        raise RuntimeError(f"{type(host).__name__} is already wrapped; call unwrap first")
    if HEAD_NAME in host._modules or hasattr(host, HEAD_NAME):
        raise RuntimeError(f"host already has an attribute {HEAD_NAME!r}; cannot attach the head")
    if any(m is head for m in host.modules()):
        raise ValueError("head: is already a submodule of the host")

    adapter = _resolve_adapter(adapter, adapter_options)
    adapter.check_host(host)
    taps = {name: resolve_submodule(host, name, what="tap") for name in dict.fromkeys(adapter.taps)}
    input_taps = {
        name: resolve_submodule(host, name, what="input tap")
        for name in dict.fromkeys(adapter.input_taps)
    }
    loss_mod, loss_name = _resolve_loss_module(host, loss_module, head)

    # every check passed: from here on the host is mutated (rolled back on failure)
    state = WrapState(
        adapter=adapter, head=head, train_mode=train_mode, eval_mode=eval_mode,
        num_steps=num_steps, sample_kwargs=sample_kwargs, loss_weight=float(loss_weight),
        seed=seed, loss_module_name=loss_name, loss_module=loss_mod,
    )  # fmt: skip
    device = _module_device(host)
    try:
        if device is not None:
            head.to(device)
        host.add_module(HEAD_NAME, head)
        handles = state.handles
        handles.append(host.register_forward_pre_hook(_ForwardStart(state)))
        for name, module in input_taps.items():
            hook = _InputHook(state, name)
            handles.append(module.register_forward_pre_hook(hook, with_kwargs=True))
        for name, module in taps.items():
            hook = _TapHook(state, name)
            handles.append(module.register_forward_hook(hook, with_kwargs=True))
        # registered after the taps so a tap on the host itself still runs inside the forward
        handles.append(host.register_forward_hook(_ForwardEnd(state), always_call=True))
        if loss_mod is not None:
            handles.append(loss_mod.register_forward_hook(_LossHook(state), with_kwargs=True))
        handles.append(host.register_load_state_dict_pre_hook(_LoadPreHook(state)))
        handles.append(host.register_load_state_dict_post_hook(_LoadPostHook(state)))
        setattr(host, _STATE_ATTR, state)
    except BaseException:
        for handle in state.handles:
            handle.remove()
        host._modules.pop(HEAD_NAME, None)
        host.__dict__.pop(_STATE_ATTR, None)
        raise
    return host


def unwrap(host: nn.Module) -> nn.Module:
    """Remove every hook and the head from a wrapped host; returns the head.

    Afterwards the host's ``state_dict`` keys and outputs are exactly those before :func:`wrap`.
    Rebuild the optimizer afterwards (it still holds the head's parameters).

    Raises:
        RuntimeError: the host is not wrapped.
        TypeError: ``host`` is a DDP/compiled wrapper (tear it down and unwrap the inner module).
    """
    _refuse_container(host, "unwrap")
    state = _require_state(host, "unwrap")
    for handle in state.handles:
        handle.remove()
    state.handles.clear()
    state.pending_loss = None
    head = host._modules.pop(HEAD_NAME, None)
    host.__dict__.pop(_STATE_ATTR, None)
    return head if head is not None else state.head


def is_wrapped(host: nn.Module) -> bool:
    """Whether ``host`` (or the module inside a DDP/compiled wrapper) carries a head."""
    return isinstance(getattr(_inner(host), "__dict__", {}).get(_STATE_ATTR), WrapState)


def get_state(host: nn.Module) -> WrapState:
    """The :class:`WrapState` of a wrapped host (DDP/compiled wrappers are looked through)."""
    return _require_state(host, "get_state")


def pop_diffusion_loss(host: nn.Module) -> Optional[Tensor]:
    """Take the pending diffusion loss (unweighted, scalar with graph) of the latest forward.

    Returns None when nothing is pending (evaluation, no ground truth, already taken). Under
    ``torch.distributed`` a training batch without ground truth leaves a zero connected to every
    head parameter instead (so DDP sees a gradient for each; see docs/SCALING.md).
    """
    state = _require_state(host, "pop_diffusion_loss")
    loss, state.pending_loss = state.pending_loss, None
    return loss


def clip_grad_norm_(
    host: nn.Module, max_norm: float, parameters: Optional[Iterable[Tensor]] = None
) -> Tuple[Tensor, Optional[Tensor]]:
    """``torch.nn.utils.clip_grad_norm_`` for a wrapped host: its head is clipped apart.

    ``wrap`` makes the head a submodule, so a loop that clips ``host.parameters()`` as one
    group lets the head's gradient norm shrink the host's step. On the rigid 3D benchmark
    (2 seeds, 100 pairs) the jointly trained host registered 0.065 [-0.125, 0.000] fewer pairs
    than the host alone with one clip over both, and 0.020 [-0.095, +0.055] fewer with the
    two clipped apart.

    Args:
        host: the host (wrapped or not); its head's parameters form the second group.
        max_norm: the largest gradient norm of each group (a finite number > 0).
        parameters: the parameters to clip (e.g. an optimizer's, which may include a loss
            module's); None = ``host.parameters()``. Those without a gradient are skipped.

    Returns:
        (the norm of the host's group before clipping, the head's or None when the host is
        not wrapped or its head has no gradient).
    """
    if isinstance(max_norm, bool) or not isinstance(max_norm, (int, float)):
        raise TypeError(f"max_norm: expected a number, got {type(max_norm).__name__}")
    if not (math.isfinite(max_norm) and max_norm > 0):
        raise ValueError(f"max_norm: expected a finite number > 0, got {max_norm!r}")
    params = [p for p in (host.parameters() if parameters is None else parameters)
              if p.grad is not None]  # fmt: skip
    head_ids = set()
    if is_wrapped(host):
        head_ids = {id(p) for p in getattr(host, HEAD_NAME).parameters()}
    own = [p for p in params if id(p) not in head_ids]
    head = [p for p in params if id(p) in head_ids]
    own_norm = torch.nn.utils.clip_grad_norm_(own, max_norm)
    head_norm = torch.nn.utils.clip_grad_norm_(head, max_norm) if head else None
    return own_norm, head_norm


def add_diffusion_loss(host: nn.Module, loss: Any) -> Any:
    """``loss + loss_weight * pending`` for hosts whose loss is a plain function.

    Args:
        host: the wrapped host (after its forward).
        loss: a scalar tensor, or any loss output the adapter's ``inject_loss`` accepts (e.g. a
            dict with ``'loss'``).

    Returns:
        The combined loss; ``loss`` itself when nothing is pending. The pending loss is cleared.
    """
    state = _require_state(host, "add_diffusion_loss")
    pending = pop_diffusion_loss(host)
    if pending is None:
        return loss
    if isinstance(loss, Tensor):
        return loss + state.loss_weight * pending
    new = state.adapter.inject_loss(loss, pending, state.loss_weight, (loss,), {})
    return loss if new is None else new


# ----- hooks (small classes rather than closures: a deepcopy of the host gets its own) ---------
class _ForwardStart:
    def __init__(self, state: WrapState) -> None:
        self.state = state

    def __call__(self, module: nn.Module, args: tuple) -> None:
        if self.state._depth == 0:
            self.state.pending_loss = None  # a pending loss belongs to one host forward
        self.state._depth += 1


class _ForwardEnd:
    def __init__(self, state: WrapState) -> None:
        self.state = state

    def __call__(self, module: nn.Module, args: tuple, output: Any) -> None:
        self.state._depth = max(0, self.state._depth - 1)


class _TapHook:
    def __init__(self, state: WrapState, tap: str) -> None:
        self.state = state
        self.tap = tap

    def __call__(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> Any:
        state = self.state
        training = module.training
        mode = state.train_mode if training else state.eval_mode
        if mode == "off" or not state.adapter.active(self.tap, training):
            return None
        tap = state.adapter.extract(module, args, kwargs, output)
        if tap is None:
            if training and _distributed():
                self._no_loss()
            return None
        if not isinstance(tap, TapData):
            raise TypeError(
                f"{state.adapter.name} adapter: extract must return TapData or None, got "
                f"{type(tap).__name__}"
            )
        if not isinstance(tap.cond, MatchingCondition):
            raise TypeError(
                f"{state.adapter.name} adapter: extract's condition must be a "
                f"MatchingCondition, got {type(tap.cond).__name__}"
            )
        if tap.target is not None and not isinstance(tap.target, Tensor):
            raise TypeError(
                f"{state.adapter.name} adapter: extract's target must be a (B, M, N) tensor or "
                f"None, got {type(tap.target).__name__}"
            )
        if training:
            self._train(tap)
            return None
        return self._evaluate(tap, module, args, kwargs, output, mode)

    def _train(self, tap: TapData) -> None:
        state = self.state
        inside = state._depth > 0
        if tap.target is None:  # e.g. a batch without ground truth: no diffusion loss
            self._no_loss()
            return
        device = tap.cond.device
        with _keep_global_rng(device):
            out = state.head.training_loss(
                tap.cond, tap.target, generator=state.training_generator(device)
            )
        loss = out.loss
        # several tapped calls in one host forward add up; a call outside a forward replaces
        if inside and state.pending_loss is not None:
            loss = state.pending_loss + loss
        state.pending_loss = loss
        state.last_loss = loss.detach()
        state.adapter.report(tap, out.loss)

    def _no_loss(self) -> None:
        """A training call without a diffusion loss: nothing pending in a single process.

        Under ``torch.distributed`` the pending loss is a zero connected to every head
        parameter instead: DDP with ``find_unused_parameters=False`` needs a gradient for each
        parameter on every rank (a rank without one would fail or hang in the all-reduce).
        """
        state = self.state
        if state._depth == 0 or state.pending_loss is None:
            state.pending_loss = _connected_zero(state.head) if _distributed() else None

    def _evaluate(self, tap, module, args, kwargs, output, mode) -> Any:
        state = self.state
        cond = tap.cond
        options = dict(state.sample_kwargs)
        if isinstance(options.get("init"), str):  # "prior", checked at wrap time
            if cond.prior is None:
                raise ValueError(
                    f"sample_kwargs init='prior': the {state.adapter.name} adapter gave no "
                    "cond.prior at this tap"
                )
            options["init"] = cond.prior
        options.setdefault("generator", state.eval_generator(cond.device))
        with torch.no_grad(), _keep_global_rng(cond.device):
            sample = state.head.sample(cond, state.num_steps, **options)
        state.last_sample = sample
        return state.adapter.write_back(sample, tap, module, args, kwargs, output, mode)


class _InputHook:
    def __init__(self, state: WrapState, tap: str) -> None:
        self.state = state
        self.tap = tap

    def __call__(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        state = self.state
        if (state.train_mode if module.training else state.eval_mode) != "off":
            state.adapter.observe(self.tap, module, args, kwargs)


class _LossHook:
    def __init__(self, state: WrapState) -> None:
        self.state = state

    def __call__(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> Any:
        state = self.state
        pending, state.pending_loss = state.pending_loss, None  # cleared: never counted twice
        if pending is None:
            return None
        return state.adapter.inject_loss(output, pending, state.loss_weight, args, kwargs)


class _LoadPreHook:
    """Notes whether the checkpoint has no ``diffreg_head.*`` key at all (a pre-wrap checkpoint)."""

    def __init__(self, state: WrapState) -> None:
        self.state = state

    def __call__(self, module, state_dict, prefix, *rest) -> None:
        head_prefix = prefix + HEAD_NAME + "."
        has_head = any(key.startswith(head_prefix) for key in state_dict)
        self.state._skip_head_prefix = None if has_head else head_prefix


class _LoadPostHook:
    """Drops the head's missing keys, only for a checkpoint with none of them."""

    def __init__(self, state: WrapState) -> None:
        self.state = state

    def __call__(self, module, incompatible_keys) -> None:
        head_prefix, self.state._skip_head_prefix = self.state._skip_head_prefix, None
        if head_prefix is not None:
            missing = incompatible_keys.missing_keys
            missing[:] = [key for key in missing if not key.startswith(head_prefix)]


# ----- helpers ---------------------------------------------------------------------------------
def _check_choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def _check_head(head: Any) -> None:
    if not isinstance(head, nn.Module):
        raise TypeError(f"head: expected an nn.Module denoiser, got {type(head).__name__}")
    for method in ("training_loss", "sample"):
        if not callable(getattr(head, method, None)):
            raise TypeError(
                f"head: {type(head).__name__} has no {method}() (expected a MatchingMatrixDenoiser)"
            )


def _check_sample_kwargs(head: nn.Module, sample_kwargs: Optional[dict]) -> dict:
    options = dict(sample_kwargs or {})
    if "num_steps" in options:
        raise ValueError("sample_kwargs: pass num_steps to wrap(), not in sample_kwargs")
    try:
        params = inspect.signature(head.sample).parameters
    except (TypeError, ValueError):
        params = {}
    if params and not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        known = [n for n in params if n not in ("cond", "num_steps")]
        unknown = [k for k in options if k not in known]
        if unknown:
            raise ValueError(
                f"sample_kwargs: unknown option(s) {', '.join(map(repr, unknown))} for "
                f"{type(head).__name__}.sample; known: {', '.join(known)}"
            )
    init = options.get("init")
    if isinstance(init, str) and init != "prior":
        raise ValueError(f"sample_kwargs: init must be a tensor or 'prior', got {init!r}")
    return options


def _resolve_adapter(adapter: Any, options: dict) -> Adapter:
    if isinstance(adapter, Adapter):
        if options:
            raise TypeError(
                f"unexpected keyword argument(s) {', '.join(options)}: adapter options are only "
                "accepted with an adapter name or class"
            )
        return adapter
    if isinstance(adapter, str):
        cls = ADAPTERS.get(adapter)
    elif isinstance(adapter, type) and issubclass(adapter, Adapter):
        cls = adapter
    else:
        raise TypeError(
            f"adapter: expected a registered name, an Adapter or an Adapter subclass, got "
            f"{type(adapter).__name__}"
        )
    try:
        built = cls(**options)
    except TypeError as exc:
        raise TypeError(f"adapter {adapter!r}: bad options: {exc}") from exc
    if not isinstance(built, Adapter):
        raise TypeError(f"adapter {adapter!r} built a {type(built).__name__}, not an Adapter")
    return built


def _resolve_loss_module(
    host: nn.Module, loss_module: Any, head: nn.Module
) -> tuple[Optional[nn.Module], Optional[str]]:
    if loss_module is None:
        return None, None
    if isinstance(loss_module, str):
        module = resolve_submodule(host, loss_module, what="loss_module")
        name = loss_module
    elif isinstance(loss_module, nn.Module):
        module, name = loss_module, type(loss_module).__name__
    else:
        raise TypeError(
            "loss_module: expected a submodule name or an nn.Module, got "
            f"{type(loss_module).__name__}"
        )
    if module is head or module is host:
        raise ValueError("loss_module: must be the host's loss module, not the host or the head")
    return module, name


def _module_device(module: nn.Module) -> Optional[torch.device]:
    first = next(itertools.chain(module.parameters(), module.buffers()), None)
    return None if first is None else first.device


def _same_device(a: torch.device, b: torch.device) -> bool:
    # "cuda" and "cuda:0" may name one device; treat a missing index as a match rather than
    # re-seeding the generator (which would repeat the noise) on every call
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def _distributed() -> bool:
    """Whether a torch.distributed process group is running (read only, nothing is set)."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def _connected_zero(head: nn.Module) -> Tensor:
    """A scalar 0 whose graph reaches every trainable head parameter (zero gradients)."""
    params = [p for p in head.parameters() if p.requires_grad]
    device = _module_device(head)
    zero = torch.zeros((), device=device if device is not None else "cpu")
    return sum((p.sum() * 0.0 for p in params), zero)


def _keep_global_rng(device: torch.device):
    """Context that restores the global RNG state of the CPU and ``device`` after the head ran.

    The head's noise comes from a private generator, but a head with dropout (or a user
    denoiser drawing from the global stream) would otherwise shift the host's random stream.
    """
    device = torch.device(device)
    if device.type in ("cpu", "meta"):
        return torch.random.fork_rng(devices=[], device_type="cuda")  # CPU state only
    return torch.random.fork_rng(devices=[device], device_type=device.type)


def _inner(host: Any) -> Any:
    """Look through DDP/DataParallel and torch.compile wrappers."""
    for _ in range(4):
        if isinstance(host, _parallel_types()):
            host = host.module
        elif _compiled_type() is not None and isinstance(host, _compiled_type()):
            host = host._orig_mod
        else:
            break
    return host


def _refuse_container(host: Any, action: str) -> None:
    if action == "wrap":
        order = "wrap the inner module first, then build the optimizer, then the wrapper"
    else:
        order = "tear the wrapper down and unwrap the inner module (host.module / _orig_mod)"
    if isinstance(host, _parallel_types()):
        raise TypeError(
            f"{action}: got a {type(host).__name__}; hooks and the head belong on the inner "
            f"module, before DistributedDataParallel: {order}"
        )
    compiled = _compiled_type()
    if compiled is not None and isinstance(host, compiled):
        raise TypeError(
            f"{action}: got a torch.compile OptimizedModule; hooks added to a compiled module are "
            f"not traced reliably, so wrap before torch.compile: {order}"
        )


def _parallel_types() -> tuple:
    from torch.nn.parallel import DataParallel, DistributedDataParallel

    return (DistributedDataParallel, DataParallel)


def _compiled_type() -> Optional[type]:
    # a compiled module exists only once dynamo is imported: never import it here (slow)
    eval_frame = sys.modules.get("torch._dynamo.eval_frame")
    return getattr(eval_frame, "OptimizedModule", None)


def _require_state(host: Any, action: str) -> WrapState:
    inner = _inner(host)
    state = inner.__dict__.get(_STATE_ATTR) if isinstance(inner, nn.Module) else None
    if not isinstance(state, WrapState):
        raise RuntimeError(
            f"{action}: {type(inner).__name__} is not wrapped (call diffreg_plugin.wrap first)"
        )
    return state
