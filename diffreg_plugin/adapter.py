"""The adapter contract: how a host's tensors become a ``MatchingCondition`` and back.

An adapter knows one host family. :func:`diffreg_plugin.wrap` installs forward hooks on the
adapter's tap submodules and, at every call, asks the adapter to

- ``extract`` the condition (features, masks, positions, the host's own matrix) and the
  ground-truth matrix from the tapped call,
- ``write_back`` the head's refined matrix at evaluation (return a new output, or edit the host's
  data in place and return None),
- ``inject_loss`` the diffusion loss into whatever the host's loss module returns.

The methods receive the raw hook arguments (``module, args, kwargs, output``), so the same contract
serves hosts that return tensors, tuples or dicts and hosts that write into a data dict in place
(ELoFTR's ``coarse_matching`` returns None and fills ``data``; its loss module writes
``data['loss']``; Lepard returns ``(conf_matrix, coarse_match)``; 2D3D-MATR returns one unbatched
output dict).
"""

from __future__ import annotations

import abc
import copy
import difflib
import inspect
from collections.abc import Mapping, MutableMapping
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Optional

from torch import Tensor, nn

if TYPE_CHECKING:
    from diffreg_plugin.condition import MatchingCondition
    from diffreg_plugin.sampling import SampleOutput

__all__ = ["Adapter", "HostCheckError", "TapData", "bind_arguments", "host_condition"]


class HostCheckError(ValueError):
    """The host does not have the submodules or forward signatures an adapter expects."""


class TapData(NamedTuple):
    """What an adapter read at a tap.

    Attributes:
        cond: the condition for the head (features must not be detached: the diffusion loss
            trains the host's features too).
        target: ground-truth matching matrix E0, (B, M, N) bool or 0/1 float; None when the
            batch carries no ground truth (then no diffusion loss is computed).
        context: whatever ``write_back`` / ``report`` need later, e.g. the host's data dict.
    """

    cond: MatchingCondition
    target: Optional[Tensor] = None
    context: Any = None


def host_condition(
    host_names: Mapping[str, tuple[str, str]], *args: Any, **kwargs: Any
) -> MatchingCondition:
    """``MatchingCondition(*args, **kwargs)``, its errors told in the host's own names.

    The condition validates its fields once (shapes, NaN / Inf: one read of the prior); an
    adapter need not repeat those checks. ``host_names`` maps a field to ``(the host's name for
    it, a hint)``, e.g. ``{"feats0": ("feat_c0", "check data['image0'] for NaN pixels")}``: a
    ``ValueError`` about that field is raised again as ``"feat_c0: <message> (<hint>)"``.
    """
    from diffreg_plugin.condition import MatchingCondition

    try:
        return MatchingCondition(*args, **kwargs)
    except ValueError as err:
        field, sep, message = str(err).partition(": ")
        if not sep or field not in host_names:
            raise
        name, hint = host_names[field]
        raise ValueError(f"{name}: {message} ({hint})") from err


def bind_arguments(module: nn.Module, args: tuple, kwargs: dict) -> dict[str, Any]:
    """Map a hooked call's positional and keyword arguments to ``module.forward``'s names.

    Defaults are filled in, so ``bind_arguments(m, (f0, f1), {})["mask0"]`` is None for a
    ``forward(feats0, feats1, mask0=None)``. Extra ``**kwargs`` stay under their own names.

    Raises:
        TypeError: the arguments do not fit the signature.
    """
    signature = inspect.signature(module.forward)
    bound = signature.bind(*args, **kwargs)
    bound.apply_defaults()
    named = dict(bound.arguments)
    for name, param in signature.parameters.items():
        if param.kind is inspect.Parameter.VAR_KEYWORD:
            named.update(named.pop(name, {}))
    return named


class Adapter(abc.ABC):
    """Base class of host adapters; subclass it and register it in ``ADAPTERS``.

    Class attributes (instances may override them, e.g. a configurable tap name):
        name: the registry name, used in messages.
        taps: dotted submodule names to hook ("" = the host itself).
        input_taps: submodules whose call inputs :meth:`observe` sees before they run (e.g. the
            host's own input dict, read before the tapped submodule needs it); empty by default.
        expected_params: tap name -> parameter names its ``forward`` must accept, in this
            relative order; checked by :meth:`check_host` before anything is mutated.
        loss_key: the key under which :meth:`inject_loss` reports the diffusion loss.

    Only :meth:`extract` is abstract. The defaults: ``write_back`` keeps the output in shadow
    mode and raises in replace mode; ``inject_loss`` handles a tensor loss and a dict with
    ``'loss'``; ``report`` does nothing; ``active`` accepts every tap in both modes.
    """

    name: ClassVar[str] = "adapter"
    taps: tuple[str, ...] = ()
    input_taps: tuple[str, ...] = ()
    loss_key: str = "loss_diffreg"  # where inject_loss reports the detached diffusion loss
    expected_params: Mapping[str, tuple[str, ...]] = {}

    # ----- checks ------------------------------------------------------------------------------
    def check_host(self, host: nn.Module) -> None:
        """Raise :class:`HostCheckError` when a tap is missing or its forward does not fit.

        Args:
            host: the model about to be wrapped; it is not modified.
        """
        if not self.taps:
            raise HostCheckError(f"{self.name} adapter: no taps configured")
        for tap in self.taps:
            module = resolve_submodule(host, tap, what=f"{self.name} adapter tap")
            expected = tuple(self.expected_params.get(tap, ()))
            if expected:
                check_signature(module, expected, where=f"{self.name} adapter tap {tap!r}")

    def observe(self, tap: str, module: nn.Module, args: tuple, kwargs: dict) -> None:  # noqa: B027
        """Called with the inputs of each ``input_taps`` submodule before it runs (optional)."""

    def active(self, tap: str, training: bool) -> bool:
        """Whether the hook at ``tap`` should act in this mode.

        Multi-tap adapters use it to split the work, e.g. a host that only scores matches at
        evaluation: train at the output dict (tap ""), write back at ``coarse_matching``.
        """
        return True

    # ----- the three conversions ---------------------------------------------------------------
    @abc.abstractmethod
    def extract(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        """Read the condition and ground truth from a tapped call.

        Args:
            module: the tapped submodule.
            args, kwargs: its call's arguments.
            output: what it returned (None for in-place hosts).

        Returns:
            TapData, or None to skip this call (nothing to refine, e.g. an empty batch).
        """

    def write_back(
        self,
        sample: SampleOutput,
        tap: TapData,
        module: nn.Module,
        args: tuple,
        kwargs: dict,
        output: Any,
        mode: str,
    ) -> Any:
        """Hand the refined matrix back to the host at evaluation.

        Args:
            sample: the head's result; ``sample.matrix`` (B, M, N).
            tap: what :meth:`extract` returned for this call.
            module, args, kwargs, output: the tapped call.
            mode: "replace" (later host stages must use the refined matrix; re-derive matches
                with the host's own method) or "shadow" (leave the host's values alone; an
                adapter may store the refined matrix next to them under a new key).

        Returns:
            The new output, or None to keep ``output`` (also after editing data in place).
        """
        if mode == "shadow":
            return None
        raise NotImplementedError(
            f"{self.name} adapter does not implement write_back; use eval_mode='shadow' or "
            "override Adapter.write_back"
        )

    def inject_loss(
        self, loss_output: Any, diffusion_loss: Tensor, weight: float, args: tuple, kwargs: dict
    ) -> Any:
        """Add ``weight * diffusion_loss`` to what the host's loss module returned.

        Args:
            loss_output: the loss module's output.
            diffusion_loss: scalar, connected to the head and the host's features.
            weight: the wrap's ``loss_weight``.
            args, kwargs: the loss module's call arguments (in-place hosts keep the loss there).

        Returns:
            The new loss output, or None to keep it (after editing the host's data in place).

        Raises:
            TypeError: the output is neither a tensor nor a mapping with ``'loss'``.

        A mapping comes back as a copy with ``'loss'`` increased and the detached diffusion loss
        reported under ``self.loss_key``.
        """
        if isinstance(loss_output, Tensor):
            return loss_output + weight * diffusion_loss
        if isinstance(loss_output, Mapping) and "loss" in loss_output:
            # a copy: the host may keep a reference to its own dict
            new = copy.copy(loss_output) if isinstance(loss_output, MutableMapping) else {}
            if not isinstance(loss_output, MutableMapping):
                new.update(loss_output)
            new["loss"] = loss_output["loss"] + weight * diffusion_loss
            new[self.loss_key] = diffusion_loss.detach()
            return new
        raise TypeError(
            f"{self.name} adapter cannot add the diffusion loss to a loss output of type "
            f"{type(loss_output).__name__} (expected a Tensor or a mapping with 'loss'); override "
            "Adapter.inject_loss, or wrap with loss_module=None and use add_diffusion_loss()"
        )

    def report(self, tap: TapData, diffusion_loss: Tensor) -> None:  # noqa: B027 (optional hook)
        """Logging hook, called after the diffusion loss of a tapped call is computed."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, taps={self.taps!r})"


# ----- helpers shared by adapters and wrap() ---------------------------------------------------
def resolve_submodule(host: nn.Module, name: str, *, what: str = "submodule") -> nn.Module:
    """``host.get_submodule(name)`` with an error that names the missing part and suggests one."""
    try:
        return host.get_submodule(name)
    except AttributeError:
        pass
    known = [n for n, _ in host.named_modules() if n]
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    listing = ", ".join(known[:12]) + (", ..." if len(known) > 12 else "")
    raise HostCheckError(
        f"{what}: host {type(host).__name__} has no submodule {name!r}.{hint} "
        f"Submodules: {listing or 'none'}"
    )


def check_signature(module: nn.Module, expected: tuple[str, ...], *, where: str) -> None:
    """Raise :class:`HostCheckError` unless ``module.forward`` accepts ``expected`` in order."""
    try:
        signature = inspect.signature(module.forward)
    except (TypeError, ValueError):  # builtins and C extensions: nothing to check
        return
    params = signature.parameters
    takes_kwargs = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    names = [n for n, p in params.items() if p.kind not in _VARIADIC]
    missing = [n for n in expected if n not in params]
    owner = f"{type(module).__name__}.forward{signature}"
    if missing and not takes_kwargs:
        raise HostCheckError(
            f"{where}: {owner} does not accept parameter(s) "
            f"{', '.join(repr(n) for n in missing)}; expected parameters {expected}"
        )
    present = [n for n in expected if n in names]
    if present != sorted(present, key=names.index):
        raise HostCheckError(
            f"{where}: {owner} takes its parameters in another order than {expected}"
        )


_VARIADIC = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
