"""The flags that several command lines share, defined once: list values, ``--plugin`` and
``--domain``, ``--map``.

Every recipe and console script builds these flags here, so that they are spelled, parsed
and refused alike:

- a list-valued flag (``--scenario``, ``--formats``, ``--cell``, ``--x-dims``) takes its
  values space-separated, comma-separated or both (``--scenario L3 L5``, ``--scenario
  L3,L5``), through :class:`ListAction`;
- ``--plugin MODULE_OR_PATH`` (repeatable) imports a user's module first, e.g. one that
  registers a domain (:func:`domains.common.register_domain`) or a scenario form; a recipe
  that runs a domain takes ``--domain NAME`` of any registered domain, checked after the
  plugins are imported (:func:`import_plugins`, :func:`check_domain`);
- ``--map`` takes a saved map or the run directory that holds it as ``map/``
  (:data:`MAP_HELP`; :func:`mmprl_rl.map_files.map_path` resolves it).

Bad input ends the program with one line naming the flag, the value and what is allowed
(argparse's ``error``, exit status 2). This module imports only the standard library until a
check needs the domain registry, so short-lived commands stay quick to start.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any

__all__ = ["MAP_HELP", "ListAction", "add_domain_argument", "add_plugin_argument",
           "check_domain", "import_plugins"]

MAP_HELP = "a saved map, or the run directory that holds it as map/"
"""The help of every ``--map`` flag (both forms are taken everywhere)."""


class ListAction(argparse.Action):
    """A list-valued flag whose values are space-separated, comma-separated or both.

    ``--scenario L3 L5``, ``--scenario L3,L5`` and ``--scenario L3, L5`` give
    ``["L3", "L5"]`` (so does one quoted ``"L3 L5"``). Each value is converted by ``item``
    and, with ``allowed``, checked against it. Repeating the flag adds to the list
    (``extend=True``, the default) or replaces it (``extend=False``, for a flag such as
    ``--cell`` that names one thing).

    Use it as ``parser.add_argument("--scenario", action=ListAction, item=str, ...)``.

    Args:
        option_strings: The flag's spellings (given by argparse).
        dest: The attribute of the parsed namespace (given by argparse).

    Keyword Args:
        item: Converts one value; a ``ValueError``, ``TypeError`` or
            ``argparse.ArgumentTypeError`` refuses it.
        allowed: The values allowed (after ``item``); shown as the metavar when none is
            given.
        what: What the values are, for the error line (``"integers"``).
        example: An example of the flag's value, for the error line (``"2,1,0,3,2,1"``).
        extend: Whether repeating the flag adds to the list (else the last one wins).
        **kwargs: The other arguments of ``add_argument`` (``default``, ``help``,
            ``metavar``, ``required``); ``nargs`` is always ``"+"``.
    """

    def __init__(self, option_strings: Sequence[str], dest: str, *,
                 item: Callable[[str], Any] = str, allowed: Iterable[Any] | None = None,
                 what: str = "values", example: str | None = None, extend: bool = True,
                 **kwargs: Any) -> None:
        kwargs.pop("nargs", None)
        self.allowed = None if allowed is None else tuple(allowed)
        if self.allowed is not None and kwargs.get("metavar") is None:
            kwargs["metavar"] = "{" + ",".join(map(str, self.allowed)) + "}"
        super().__init__(option_strings, dest, nargs="+", **kwargs)
        self.item, self.what, self.example, self.extend = item, what, example, extend

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        tokens = [values] if isinstance(values, str) else list(values)
        flag = option_string or self.option_strings[0]
        text = " ".join(tokens)
        parts = [part for token in tokens for part in re.split(r"[,\s]+", token) if part]
        if not parts:
            parser.error(f"{flag} {text!r}: expected at least one value")
        converted = []
        for part in parts:
            try:
                value = self.item(part)
            except (TypeError, ValueError, argparse.ArgumentTypeError):
                example = f", e.g. {self.example}" if self.example else ""
                parser.error(f"{flag} {text!r}: must be comma-separated {self.what} (or "
                             f"space-separated){example}")
            if self.allowed is not None and value not in self.allowed:
                parser.error(f"{flag} {part!r}: not allowed; choose from "
                             f"{', '.join(map(str, self.allowed))} (comma- or "
                             f"space-separated)")
            converted.append(value)
        previous = getattr(namespace, self.dest, None)
        if self.extend and previous is not None and previous is not self.default:
            converted = [*previous, *converted]
        setattr(namespace, self.dest, converted)


def add_plugin_argument(parser: argparse.ArgumentParser, *,
                        examples: str = "a custom domain, scenario form or emitter") -> None:
    """Adds ``--plugin MODULE_OR_PATH`` (repeatable; ``args.plugin``, a list).

    Keyword Args:
        examples: What such a module registers, for the help.
    """
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_PATH",
                        help=f"import a module (or .py file) first, e.g. one that registers "
                             f"{examples}; repeatable")


def add_domain_argument(parser: argparse.ArgumentParser, *, default: str) -> None:
    """Adds ``--domain NAME``: a built-in domain or one a ``--plugin`` registers (checked
    by :func:`check_domain` once the plugins are imported, not by argparse's choices).

    Keyword Args:
        default: The domain when the flag is left out.
    """
    parser.add_argument("--domain", default=default, metavar="NAME",
                        help=f"the robot: walker2d, hexapod or a domain a --plugin "
                             f"registers (default: {default})")


def import_plugins(parser: argparse.ArgumentParser, plugins: Sequence[str]) -> None:
    """Imports each ``--plugin`` in order; one that cannot be imported ends the program
    with one line naming it (argparse's ``error``, exit status 2)."""
    from domains.common.contract import DomainContractError
    from mmprl_rl.plugins import import_plugin

    for plugin in plugins:
        try:
            import_plugin(plugin)
        except (ValueError, DomainContractError) as err:  # a domain it registers: its contract
            parser.error(f"--plugin {plugin!r}: {err}")


def check_domain(parser: argparse.ArgumentParser, name: str) -> None:
    """Ends the program with one line naming ``name`` and the registered domains unless
    ``name`` is one of them (call it after :func:`import_plugins`)."""
    from domains.common import registry

    if name not in registry.DOMAINS:
        parser.error(f"argument --domain: {name!r} is unknown; allowed: "
                     f"{sorted(registry.DOMAINS)} (or a domain a --plugin registers)")
