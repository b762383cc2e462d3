"""An adapter built from user callables, for hosts without a dedicated adapter.

Example::

    def extract(module, args, kwargs, output):
        a = bind_arguments(module, args, kwargs)
        cond = MatchingCondition(a["feats0"], a["feats1"], a["mask0"], a["mask1"])
        return cond, a["data"].get("gt_matrix")  # target None = no loss for this batch

    wrap(host, "generic", head, tap="matcher", extract=extract, loss_module="criterion")
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, MutableMapping
from typing import Any, Callable, Optional, Sequence, Union

from torch import Tensor, nn

from diffreg_plugin.adapter import Adapter, TapData
from diffreg_plugin.registry import ADAPTERS

__all__ = ["GenericAdapter"]

ExtractFn = Callable[[nn.Module, tuple, dict, Any], Any]


@ADAPTERS.register("generic")
class GenericAdapter(Adapter):
    """Adapter whose conversions are user callables.

    Args:
        tap: dotted name of the submodule to hook ("" = the host itself).
        extract: ``extract(module, args, kwargs, output)`` -> ``(cond, target)``, a
            :class:`TapData`, or None to skip the call. ``target`` (B, M, N) may be None.
        inject: ``inject(loss_output, diffusion_loss, weight, args, kwargs)`` -> new loss output
            or None (after an in-place edit); default: :meth:`Adapter.inject_loss`.
        write_back: ``write_back(sample, tap_data, module, args, kwargs, output)`` -> new output
            or None, used in eval_mode "replace". Default: a tensor output of the sample's shape
            is replaced by ``sample.matrix``; a mapping output gets a copy with ``matrix_key``
            replaced. In eval_mode "shadow" the host output is left alone (the sample is kept in
            ``get_state(host).last_sample``).
        expected_params: parameter names the tap's forward must accept (checked before wrapping),
            a sequence for ``tap`` or a mapping tap -> names.
        matrix_key: the key of the matching matrix in a mapping output (default write-back).
    """

    name = "generic"

    def __init__(
        self,
        tap: str,
        extract: ExtractFn,
        inject: Optional[Callable[..., Any]] = None,
        write_back: Optional[Callable[..., Any]] = None,
        expected_params: Union[Sequence[str], Mapping[str, Sequence[str]], None] = None,
        *,
        matrix_key: str = "conf_matrix",
    ) -> None:
        if not isinstance(tap, str):
            raise TypeError(f"tap: expected a dotted submodule name, got {type(tap).__name__}")
        for arg, fn in (("extract", extract), ("inject", inject), ("write_back", write_back)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{arg}: expected a callable, got {type(fn).__name__}")
        if extract is None:
            raise TypeError("extract: the generic adapter needs an extract callable")
        self.taps = (tap,)
        self._extract = extract
        self._inject = inject
        self._write_back = write_back
        self.matrix_key = matrix_key
        if expected_params is None:
            self.expected_params = {}
        elif isinstance(expected_params, Mapping):
            self.expected_params = {k: tuple(v) for k, v in expected_params.items()}
        elif isinstance(expected_params, str):
            raise TypeError("expected_params: expected a sequence of names, got a str")
        else:
            self.expected_params = {tap: tuple(expected_params)}

    def extract(
        self, module: nn.Module, args: tuple, kwargs: dict, output: Any
    ) -> Optional[TapData]:
        found = self._extract(module, args, kwargs, output)
        if found is None or isinstance(found, TapData):
            return found
        if isinstance(found, tuple) and len(found) == 2:
            return TapData(found[0], found[1], None)
        raise TypeError(
            "generic adapter: extract must return (cond, target), a TapData or None, got "
            f"{type(found).__name__}"
        )

    def write_back(self, sample, tap, module, args, kwargs, output, mode):
        if mode == "shadow":
            return None
        if self._write_back is not None:
            return self._write_back(sample, tap, module, args, kwargs, output)
        matrix = sample.matrix
        if isinstance(output, Tensor) and output.shape == matrix.shape:
            return matrix.to(output.dtype)
        if isinstance(output, Mapping) and self.matrix_key in output:
            # a copy: the host may hold on to its own dict
            new = copy.copy(output) if isinstance(output, MutableMapping) else dict(output)
            new[self.matrix_key] = matrix.to(output[self.matrix_key].dtype)
            return new
        raise TypeError(
            f"generic adapter: cannot write the refined matrix {tuple(matrix.shape)} into an "
            f"output of type {type(output).__name__}; pass write_back= (or matrix_key=) or use "
            "eval_mode='shadow'"
        )

    def inject_loss(self, loss_output, diffusion_loss, weight, args, kwargs):
        if self._inject is not None:
            return self._inject(loss_output, diffusion_loss, weight, args, kwargs)
        return super().inject_loss(loss_output, diffusion_loss, weight, args, kwargs)

    def __repr__(self) -> str:
        return f"GenericAdapter(tap={self.taps[0]!r}, extract={_name(self._extract)})"


def _name(fn: Any) -> str:
    return getattr(fn, "__qualname__", type(fn).__name__)
