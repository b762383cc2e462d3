"""Frozen configuration dataclasses with strict keys and a JSON round trip."""

from __future__ import annotations

import dataclasses
import difflib
import json
from typing import Any, Mapping, TypeVar

C = TypeVar("C", bound="Config")


class Config:
    """Mixin for ``@dataclasses.dataclass(frozen=True)`` configs.

    Unknown keys raise a ``ValueError`` that suggests the closest known key, so a misspelled
    option never passes silently.
    """

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def check_keys(cls, keys: Any) -> None:
        known = cls.field_names()
        for key in keys:
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(
                    f"{cls.__name__}: unknown option {key!r}{hint} "
                    f"Known options: {', '.join(known)}"
                )

    @classmethod
    def from_dict(cls: type[C], values: Mapping[str, Any]) -> C:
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
