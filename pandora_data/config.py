"""Stage configurations: one frozen, validated dataclass per stage.

Every stage option is named ``<stage>.<field>`` (``retarget.press_depth_m``) and has one home: a
field of its stage's config dataclass, with its type, default and unit. Values come in layers,
later ones winning: the dataclass defaults, the song's ``[songs.options]`` table in the manifest,
then the run's options (the CLI's ``--set stage.field=value`` and the named flags). The built
config is what the runner hashes as the stage's params, so any change of a value reruns the stage.

A stage declares its config with the decorator::

    @stage_config("retarget")
    class RetargetConfig:
        press_depth_m: float = 0.01
        \"\"\"...\"\"\"

and reads it with ``ctx.config(RetargetConfig)`` (:meth:`pandora_data.runner.StageContext.config`).
Unknown options, values of the wrong type, and non-finite numbers are user errors naming the
option and the valid names.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pandora_data.errors import PandoraError

T = TypeVar("T")

_REGISTRY: dict[str, type] = {}
# Option prefixes that are run settings rather than stage options (no config dataclass).
RUN_PREFIXES = ("ray",)
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def stage_config(stage: str) -> Callable[[type[T]], type[T]]:
    """Class decorator: makes ``cls`` a frozen dataclass and registers it as ``stage``'s config."""

    def wrap(cls: type[T]) -> type[T]:
        if not dataclasses.is_dataclass(cls):
            cls = dataclasses.dataclass(frozen=True)(cls)
        cls.STAGE = stage  # type: ignore[attr-defined]
        _REGISTRY[stage] = cls
        return cls

    return wrap


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _cast(name: str, tp: Any, raw: Any) -> Any:
    """``raw`` (a TOML value or a CLI string) as type ``tp``; ValueError with the reason."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if raw is None or (isinstance(raw, str) and raw.strip().lower() in ("none", "null", "")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _cast(name, inner[0], raw)
        raise ValueError(f"unsupported option type {tp}")
    if tp is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in _TRUE + _FALSE:
            return raw.strip().lower() in _TRUE
        raise ValueError("must be true or false")
    if tp is int:
        if isinstance(raw, bool):
            raise ValueError("must be an integer")
        if isinstance(raw, int):
            return raw
        if isinstance(raw, str):
            try:
                return int(raw.strip())
            except ValueError:
                pass
        if isinstance(raw, float) and raw.is_integer():
            return int(raw)
        raise ValueError("must be an integer")
    if tp is float:
        if isinstance(raw, bool):
            raise ValueError("must be a number")
        try:
            v = float(raw.strip() if isinstance(raw, str) else raw)
        except (TypeError, ValueError):
            raise ValueError("must be a number") from None
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v
    if tp is str:
        if isinstance(raw, str):
            return raw
        if isinstance(raw, bool):  # a TOML true/false for a string option such as "auto|true|false"
            return "true" if raw else "false"
        raise ValueError("must be a string")
    if tp is Path:
        if isinstance(raw, str | Path):
            return Path(raw)
        raise ValueError("must be a path")
    raise ValueError(f"unsupported option type {tp}")


def config_class(stage: str) -> type:
    """The registered config dataclass of ``stage`` (importing its stage module)."""
    if stage not in _REGISTRY:
        _import_stage(stage)
    if stage not in _REGISTRY:
        raise PandoraError(f"unknown option prefix {stage!r}: no stage has a config of that name; "
                           f"stages with options: {', '.join(sorted(known_stages()))}")
    return _REGISTRY[stage]


def known_stages() -> list[str]:
    from pandora_data.stages import STAGE_ORDER

    for st in STAGE_ORDER:
        _import_stage(st)
    return sorted(_REGISTRY)


def _import_stage(stage: str) -> None:
    """Imports ``pandora_data.stages.<stage>`` (which registers its config), if there is one.

    Only the stage module itself may be missing (an unknown prefix); a dependency it fails to
    import is a broken install and is raised, not reported as an unknown option.
    """
    name = f"pandora_data.stages.{stage}"
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as e:
        if e.name != name:
            raise


def option_names(stage: str) -> list[str]:
    """``stage.field`` for every field of the stage's config."""
    return [f"{stage}.{f.name}" for f in dataclasses.fields(config_class(stage))]


def build_config(cls: type[T], *layers: Mapping[str, Any], where: Iterable[str] = ()) -> T:
    """``cls`` from its defaults overridden by ``layers`` (later wins).

    Args:
        cls: a config registered with :func:`stage_config`.
        layers: option mappings ``{"stage.field": value}``; keys of other stages are ignored.
        where: per layer, where it came from (for messages), e.g. "manifest x.toml, song 'a'".

    Raises:
        PandoraError: an unknown ``stage.field``, or a value that does not fit the field's type
            or the config's own checks (a ``validate()`` method raising ValueError).
    """
    stage = cls.STAGE  # type: ignore[attr-defined]
    types = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    labels = list(where)
    for i, layer in enumerate(layers):
        src = f" ({labels[i]})" if i < len(labels) and labels[i] else ""
        for key, raw in layer.items():
            prefix, _, fld = key.partition(".")
            if prefix != stage:
                continue
            if fld not in names:
                raise PandoraError(f"unknown option {key!r}{src}; {stage} options are: "
                                   f"{', '.join(sorted(names))}")
            try:
                values[fld] = _cast(key, types[fld], raw)
            except ValueError as e:
                raise PandoraError(f"option {key}={raw!r}{src}: {e}") from None
    cfg = cls(**values)
    check = getattr(cfg, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as e:
            raise PandoraError(f"{stage} options: {e}") from None
    return cfg


def config_params(cfg: Any) -> dict[str, Any]:
    """The config as JSON-ready params (hashed by the runner, written into the stage report)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = str(v) if isinstance(v, Path) else v
    return out


def check_options(options: Mapping[str, Any], where: str = "") -> None:
    """Validates every ``stage.field`` key of ``options`` (types included) before work starts."""
    for key in options:
        prefix, dot, fld = key.partition(".")
        if not dot or not fld:
            raise PandoraError(f"option {key!r}{f' ({where})' if where else ''}: "
                               "options are named stage.field, e.g. retarget.press_depth_m")
        if prefix in RUN_PREFIXES:
            continue
        build_config(config_class(prefix), {k: v for k, v in options.items()
                                            if k.startswith(prefix + ".")}, where=[where])


def parse_assignments(items: Iterable[str]) -> dict[str, str]:
    """CLI ``--set stage.field=value`` strings as an options dict (values cast later)."""
    out: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise PandoraError(f"--set {item!r}: expected stage.field=value, "
                               "e.g. --set retarget.press_depth_m=0.01")
        out[key] = value.strip()
    return out


def flatten_options(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A manifest ``[songs.options]`` table (nested ``[songs.options.retarget]`` tables or dotted
    keys) as flat ``stage.field`` keys."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_options(v, key))
        else:
            out[key] = v
    return out
