"""Stage configs, for every layer: one frozen dataclass per stage, beside the rule it configures.

Each field is written once, with its default, its bounds and a one-line description:

    capacity: Annotated[int, configs.field("C, samples kept", ge=1)] = 4096

(`field` is ``pydantic.Field`` with the description first.)
`stage_config` makes the class a frozen dataclass that checks those bounds (and Literal
choices) whenever it is built, so the library refuses a bad value as the run config does.
`pipeline.config.RunConfig` embeds these classes as its sections (pydantic validates standard
dataclasses), so a field's default, bound and description reach the run config, its stage
keys, ``--help`` (`r2lpl config`) and docs/config.md without being restated anywhere.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, TypeVar

import pydantic

T = TypeVar("T")


def field(description: str, **bounds: Any) -> Any:
    """The metadata of one config field: its one-line description and its bounds (ge, gt, le, lt)."""
    return pydantic.Field(description=description, **bounds)


def stage_config(cls: type[T]) -> type[T]:
    """Class decorator: a frozen dataclass whose fields are checked against their annotations
    (after the class's own ``__post_init__``, which may normalise values and check relations)."""
    own = cls.__dict__.get("__post_init__")

    def __post_init__(self) -> None:
        if own is not None:
            own(self)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                _adapter(type(self), f.name).validate_python(value)
            except pydantic.ValidationError as e:
                label = getattr(type(self), LABEL, type(self).__name__)
                raise ValueError(f"{label} {f.name}: {e.errors()[0]['msg']}, got {value!r}") from None

    cls.__post_init__ = __post_init__
    return dataclasses.dataclass(frozen=True)(cls)


@functools.lru_cache(maxsize=None)
def _adapter(cls: type, name: str) -> pydantic.TypeAdapter:
    hint = typing.get_type_hints(cls, include_extras=True)[name]
    return pydantic.TypeAdapter(hint)


LABEL = "label"  # ClassVar name: the stage's name in error messages ("retrieval mode: ...")
NOT_KEYED = "not_keyed"  # ClassVar name: fields that change how fast a stage runs, never what it writes


def as_json(cfg: Any) -> dict[str, Any]:
    """A config (dataclass or pydantic model) as plain JSON-able data, as the run config stores it."""
    return pydantic.TypeAdapter(type(cfg)).dump_python(cfg, mode="json")


def key_section(cfg: Any) -> dict[str, Any]:
    """The config as the dict a stage key hashes: `as_json` less its ``not_keyed`` fields."""
    skip = set(getattr(cfg, NOT_KEYED, ()))
    return {k: v for k, v in as_json(cfg).items() if k not in skip}


_BOUNDS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<", "min_length": "length >="}


def describe(cls: type) -> list[tuple[str, str, Any, str]]:
    """(field, type and bounds, default, description) of every field of a config class, in order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        infos = [m for m in getattr(hint, "__metadata__", ()) if isinstance(m, pydantic.fields.FieldInfo)]
        bounds = [f"{_BOUNDS[k]} {getattr(c, k)}" for info in infos for c in info.metadata
                  for k in _BOUNDS if hasattr(c, k)]
        base = typing.get_args(hint)[0] if infos else hint
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        text = next((i.description for i in infos if i.description), "")
        out.append((f.name, ", ".join([_type_name(base), *bounds]), default, text))
    return out


def _type_name(hint: Any) -> str:
    if isinstance(hint, type):
        return hint.__name__
    return str(hint).replace("typing.", "").replace("r2lpl.", "")
