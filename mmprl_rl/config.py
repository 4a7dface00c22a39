"""Typed, nested configuration: one way to save, load, look up and override any config.

Every configuration of the project is a frozen dataclass whose fields are plain values,
tuples, dicts or other such dataclasses (e.g. ``RunConfig.emitter.ddpg.batch_size``).
This module converts them to and from JSON-able dicts by their type hints, so a config
class needs no ``to_dict``/``from_dict`` of its own, and applies the command line's
overrides:

* :func:`to_dict` / :func:`from_dict`: the saved form (``config.json``, checkpoints);
  unknown keys and values of the wrong type raise :class:`ConfigError` naming the field;
* :func:`load_file`: a JSON or YAML file of (part of) a config, as the recipes'
  ``--config FILE`` reads it;
* :func:`apply_overrides`: dotted ``key=value`` assignments (``--set
  emitter.ddpg.batch_size=128``), values parsed as YAML scalars/lists;
* :func:`lookup`: one preset table lookup with one error type.

A field typed with a base class that has a registry (:class:`Registered`) is stored with
its ``kind`` (``{"kind": "mmprl", ...}``), so a run config can hold any emitter's config,
including one a user registers in their own module.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, Union

__all__ = [
    "Config",
    "ConfigError",
    "Registered",
    "apply_overrides",
    "from_dict",
    "load_file",
    "lookup",
    "merge",
    "to_dict",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value, key, preset or file that cannot be used (says which)."""


class Config:
    """Mixin of every config dataclass: the generic conversions as methods."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (:func:`to_dict`)."""
        return to_dict(self)

    @classmethod
    def from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
        """Inverse of :meth:`to_dict` (:func:`from_dict`); unknown keys raise."""
        return from_dict(cls, data)

    def replace(self: T, **changes: Any) -> T:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


class Registered(Config):
    """Base of config classes stored by name (``kind``), e.g. emitter configs.

    A subclass that sets ``kind = "name"`` is registered under its base's table, and a
    field typed with the base accepts any registered subclass. ``to_dict`` writes the
    ``kind``, ``from_dict`` reads it back.
    """

    kind: ClassVar[str] = ""
    _registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # a class that defines its own ``_registry`` is a new root (e.g. EmitterConfig)
        if "_registry" not in cls.__dict__ and cls.__dict__.get("kind"):
            root = next(b for b in cls.__mro__[1:] if "_registry" in b.__dict__)
            root._registry[cls.kind] = cls

    @classmethod
    def registered(cls) -> dict[str, type]:
        """The kinds registered under this base, by name."""
        root = next(b for b in cls.__mro__ if "_registry" in b.__dict__)
        return dict(root._registry)


def to_dict(config: Any) -> Any:
    """The JSON-able form of a config dataclass (nested), tuples as lists."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        out: dict[str, Any] = {}
        if isinstance(config, Registered):
            out["kind"] = type(config).kind
        for f in dataclasses.fields(config):
            if f.init:
                out[f.name] = to_dict(getattr(config, f.name))
        return out
    if isinstance(config, tuple | list):
        return [to_dict(v) for v in config]
    if isinstance(config, Mapping):
        return {str(k): to_dict(v) for k, v in config.items()}
    if isinstance(config, Path):
        return str(config)
    return config


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, where: str) -> Any:
    """``value`` as type ``tp`` (recursively), or :class:`ConfigError` naming ``where``."""
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(arg, value, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else
                          f"{where}: {value!r} is none of {_type_name(tp)}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not allowed; allowed: "
                              f"{', '.join(map(repr, args))}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, f"{where}[{i}]")
                     for i, (a, v) in enumerate(zip(args or [Any] * len(value), value,
                                                    strict=True)))
    if origin in (list, Iterable):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_convert(args[0] if args else Any, v, f"{where}[{i}]")
                for i, v in enumerate(value)]
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        if isinstance(vt, type) and issubclass(vt, Registered):
            # ``null`` for an entry removes it (:func:`merge`), also where there is none
            value = {k: v for k, v in value.items() if v is not None}
        return {k: _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, where=where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                isinstance(value, float) and not value.is_integer()):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: Mapping[str, Any], *, where: str | None = None) -> T:
    """Builds config class ``cls`` from :func:`to_dict`'s form (or a part of it).

    Missing keys take the field defaults; a ``kind`` key picks the registered subclass
    of a :class:`Registered` base.

    Raises:
        ConfigError: For an unknown key, an unknown kind, or a value of the wrong type
            (the message names the dotted field), or a value the class itself rejects.
    """
    where = where or cls.__name__
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of fields, got {data!r}")
    data = dict(data)
    if issubclass(cls, Registered) and ("kind" in data or not cls.kind):
        kind = data.pop("kind", None)
        known = cls.registered()
        if kind not in known:
            raise ConfigError(f"{where}.kind: unknown kind {kind!r}; known: {sorted(known)}")
        if not issubclass(known[kind], cls):
            raise ConfigError(f"{where}.kind: {kind!r} is not a {cls.__name__}")
        cls = known[kind]
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(unknown)}; allowed: {', '.join(sorted(fields))}")
    kwargs = {name: _convert(hints[name], value, f"{where}.{name}")
              for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def merge(config: T, changes: Mapping[str, Any]) -> T:
    """``config`` with a nested mapping of changes applied (as a ``--config`` file's).

    A change to a nested config field merges into it; a ``kind`` that differs from the
    current one replaces the nested config with the new kind's defaults first; ``None``
    for an entry of a mapping of registered configs (``side_emitters.NAME``) removes it,
    and is no change where the mapping has no such entry (a resumed run's own flags).
    """
    base = to_dict(config)

    def deep(into: dict[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
        if "kind" in new and into.get("kind") != new["kind"]:
            into = {}
        for key, value in new.items():
            if value is None and isinstance(into.get(key), dict) and "kind" in into[key]:
                del into[key]
            elif isinstance(value, Mapping) and isinstance(into.get(key), dict):
                into[key] = deep(dict(into[key]), value)
            else:
                into[key] = value
        return into

    return from_dict(type(config), deep(base, changes))


def _parse_value(text: str) -> Any:
    """A ``--set`` value: YAML, with numbers such as ``1e6`` read as numbers.

    (YAML 1.1 reads ``1e6`` and ``1e-3`` as text: they need a dot there.)
    """
    import yaml

    try:
        value = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        return text
    if isinstance(value, str):
        for number in (int, float):
            try:
                return number(value)
            except ValueError:
                pass
    return value


def apply_overrides(config: T, assignments: Iterable[str]) -> T:
    """``config`` with dotted ``key=value`` assignments applied together.

    Values are read as YAML (``128``, ``1e-3``, ``true``, ``[64, 64]``, ``null``, text).
    The assignments are merged first (a later one wins for the same key) and the result
    is checked once, so fields that must agree can be changed together (e.g.
    ``emitter.num_agents=4`` and ``emitter.i_init=[1, 1, 2, 2]``).

    Raises:
        ConfigError: For an assignment without ``=``, or a key or value the config does
            not take (the message names it and what is allowed).
    """
    parsed = []
    for item in assignments:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. "
                              f"emitter.ddpg.batch_size=128")
        parsed.append((item, key.strip().split("."), _parse_value(text)))
    # a change of kind comes first: the other keys are checked against the new kind
    kinds = [p for p in parsed if p[1][-1] == "kind"]
    if kinds:
        config = merge(config, _nest([(parts, value) for _, parts, value in kinds]))
    for item, parts, _ in parsed:
        _check_path(config, parts, item)
    return merge(config, _nest([(parts, value) for _, parts, value in parsed])) \
        if parsed else config


def _nest(assignments: Iterable[tuple[list[str], Any]]) -> dict[str, Any]:
    """``[(["a", "b"], 1), (["a", "c"], 2)]`` as ``{"a": {"b": 1, "c": 2}}`` (later wins)."""
    changes: dict[str, Any] = {}
    for parts, value in assignments:
        node = changes
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = value
    return changes


def _check_path(config: Any, parts: list[str], item: str) -> None:
    node = config
    for i, part in enumerate(parts):
        if not (dataclasses.is_dataclass(node) and not isinstance(node, type)):
            if isinstance(node, Mapping):
                return  # free-form dict fields (e.g. task_kwargs) take any key
            raise ConfigError(f"--set {item!r}: {'.'.join(parts[:i])} is a value, not a "
                              f"group of fields")
        names = [f.name for f in dataclasses.fields(node) if f.init]
        if part == "kind" and isinstance(node, Registered):
            return
        if part not in names:
            where = ".".join(parts[:i]) or type(config).__name__
            raise ConfigError(f"--set {item!r}: {where} has no field {part!r}; fields: "
                              f"{', '.join(names)}")
        node = getattr(node, part)


def load_file(path: str | Path) -> dict[str, Any]:
    """The mapping in a ``.json``, ``.yaml`` or ``.yml`` file (for :func:`merge`).

    Raises:
        ConfigError: The file is missing, of another type, or not a mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    text = path.read_text()
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            raise ConfigError(f"config file {str(path)!r}: expected .json, .yaml or .yml")
    except ConfigError:
        raise
    except Exception as err:  # noqa: BLE001 - JSON or YAML syntax errors
        raise ConfigError(f"config file {str(path)!r} cannot be read: {err}") from err
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of fields")
    return dict(data)


def lookup(table: Mapping[str, T], name: str, *, what: str) -> T:
    """``table[name]``, or :class:`ConfigError` listing the names (``what``: for the message)."""
    if name not in table:
        raise ConfigError(f"unknown {what} {name!r}; known: {', '.join(sorted(table))}")
    return table[name]
