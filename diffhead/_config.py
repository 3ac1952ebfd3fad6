"""One JSON round trip for the frozen config dataclasses (heads, training runs)."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

C = TypeVar("C", bound="DictConfig")


class DictConfig:
    """Mixin for frozen dataclasses: `to_dict`, strict `from_dict`, `replace`.

    `from_dict` refuses unknown keys (naming the valid ones), so a config saved by another
    version fails loudly instead of being silently half-read; values are validated by the
    dataclass's own `__post_init__`.
    """

    def to_dict(self) -> dict:
        """JSON-ready dict; `type(c).from_dict(c.to_dict()) == c`."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[C], d: dict) -> C:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}; valid: "
                             f"{', '.join(sorted(names))}")  # fmt: skip
        return cls(**d)

    def replace(self: C, **changes) -> C:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]
