"""Frozen configuration dataclasses with strict keys and a JSON round trip."""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
from typing import Any, ClassVar, Mapping, TypeVar

C = TypeVar("C", bound="Config")


class Config:
    """Mixin for ``@dataclasses.dataclass(frozen=True)`` configs.

    Unknown keys raise a ``ValueError`` that suggests the closest known key, so a misspelled
    option never passes silently. At construction every field declared ``int``, ``float``,
    ``bool`` or ``str`` (or ``Optional`` of one) is checked for its type (an int is never a bool,
    a float is finite), and the fields named in ``BOUNDS`` for their range; a subclass with its
    own ``__post_init__`` calls ``super().__post_init__()`` first.

    Options a later version removed are named in ``RETIRED`` with the values that meant "off":
    loading a saved config (:meth:`from_dict`, :meth:`from_json`) drops such a key silently
    when it holds one of them and refuses any other value (the saved model relied on the
    removed behaviour); setting one (construction, :meth:`replace`) raises, naming the key.
    """

    #: field -> (low, high): the closed range of an int or float field; None = unbounded.
    #: A float field whose low is the string "> 0" must be strictly positive.
    BOUNDS: ClassVar[Mapping[str, tuple]] = {}

    #: removed option -> the values it could hold while off (e.g. ``{"refit": (False,)}``).
    RETIRED: ClassVar[Mapping[str, tuple]] = {}

    def __post_init__(self) -> None:
        self.validate_fields()

    def validate_fields(self) -> None:
        """Raise a ValueError naming the first field of a wrong type or out of its range."""
        owner = type(self).__name__
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
            optional = kind.startswith("Optional[") and kind.endswith("]")
            base = kind[len("Optional[") : -1] if optional else kind
            value = getattr(self, f.name)
            if value is None and optional:
                continue
            where = f"{owner}.{f.name}"
            if base == "int":
                if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                    raise ValueError(f"{where}: expected an int, got {value!r}")
            elif base == "float":
                if isinstance(value, bool) or not isinstance(value, numbers.Real):
                    raise ValueError(f"{where}: expected a float, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"{where}: expected a finite float, got {value!r}")
            elif base == "bool" and not isinstance(value, bool):
                raise ValueError(f"{where}: expected True or False, got {value!r}")
            elif base == "str" and not isinstance(value, str):
                raise ValueError(f"{where}: expected a str, got {value!r}")
            bounds = self.BOUNDS.get(f.name)
            if bounds is not None and value is not None:
                low, high = bounds
                if low == "> 0":
                    if not value > 0:
                        raise ValueError(f"{where}: expected a value > 0, got {value!r}")
                elif (low is not None and value < low) or (high is not None and value > high):
                    span = f">= {low}" if high is None else f"in [{low}, {high}]"
                    raise ValueError(f"{where}: expected a value {span}, got {value!r}")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def check_keys(cls, keys: Any) -> None:
        known = cls.field_names()
        for key in keys:
            if key in cls.RETIRED and key not in known:
                raise ValueError(
                    f"{cls.__name__}: option {key!r} was removed (a switched-off experiment "
                    "that measured no better); drop it"
                )
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(
                    f"{cls.__name__}: unknown option {key!r}{hint} "
                    f"Known options: {', '.join(known)}"
                )

    @classmethod
    def drop_retired(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """``values`` without the :attr:`RETIRED` keys that hold an off value.

        Raises:
            ValueError: a retired key holds another value, naming the key and its off values.
        """
        out = dict(values)
        known = cls.field_names()
        for key, off in cls.RETIRED.items():
            if key not in out or key in known:
                continue
            value = out.pop(key)
            if not any(value == v and isinstance(value, bool) == isinstance(v, bool) for v in off):
                allowed = " or ".join(repr(v) for v in off)
                raise ValueError(
                    f"{cls.__name__}: option {key!r} was removed (a switched-off experiment "
                    f"that measured no better); a saved config loads only with it off "
                    f"({allowed}), got {value!r}"
                )
        return out

    @classmethod
    def from_dict(cls: type[C], values: Mapping[str, Any]) -> C:
        """Build from a mapping of field values (a saved config): strict keys, retired ones
        dropped at their off values (:meth:`drop_retired`)."""
        values = cls.drop_retired(values)
        cls.check_keys(values)
        return cls(**values)  # type: ignore[call-arg]

    def replace(self: C, **overrides: Any) -> C:
        self.check_keys(overrides)
        return dataclasses.replace(self, **overrides)  # type: ignore[type-var]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        values = json.loads(text)
        # JSON has no tuples: restore fields declared as tuples.
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if isinstance(f.default, tuple) and isinstance(values.get(f.name), list):
                values[f.name] = tuple(values[f.name])
        return cls.from_dict(values)
