"""A registry that turns scenario names ("L3", "S-5", "T25", ...) into scenario objects.

The paper (Sec. IV-B) tests each robot in named situations: damage, a changed body or a
changed world. Every domain keeps one :class:`ScenarioRegistry`; a form is a regular
expression plus a builder, so users can register forms of their own from outside the
package (``registry.register(...)``) and every recipe that takes ``--scenario`` sees them.

A scenario that changes the robot carries an ``mjcf_edit`` hook. In every domain the hook
receives the model as a ``dm_control.mjcf.RootElement`` (dm_control's documented MJCF
object model) before it is compiled; :class:`MjcfEdit` makes a hook that is compared by
value, so that a domain can cache the model text it makes.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dm_control import mjcf

__all__ = ["MjcfEdit", "Scenario", "ScenarioRegistry", "UnknownScenarioError", "cacheable_edit"]


class UnknownScenarioError(ValueError):
    """A scenario name that matches none of a domain's registered forms."""


@dataclass(frozen=True)
class Scenario:
    """One named situation of a domain.

    Attributes:
        name: The canonical name, e.g. ``"L3"``.
        kind: The form it was parsed by, e.g. ``"limited_joint"``.
        params: What the domain needs to build it (joint index, radius, angle, ...).
        description: One human-readable line.
        mjcf_edit: Optional hook ``f(root: mjcf.RootElement) -> None`` that edits the
            domain's model tree in place before it is compiled; lets a user-registered
            scenario change the robot or the world.
    """

    name: str
    kind: str
    params: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    mjcf_edit: Callable[[mjcf.RootElement], None] | None = field(default=None, compare=False)


@dataclass(frozen=True)
class MjcfEdit:
    """An ``mjcf_edit`` hook made of a function and its keyword arguments, equal by value.

    ``MjcfEdit.of(f, x=1)(root)`` calls ``f(root, x=1)``. Two edits with the same function
    and equal arguments are equal and hash alike, so a domain caches the MJCF text of each
    such edit instead of rebuilding the tree for every environment (the built-in scenarios
    use it). The function must depend on nothing but the tree and its arguments; a plain
    function or ``functools.partial`` works as a hook too, but is applied anew each time.

    Attributes:
        function: ``f(root, **kwargs) -> None``, editing ``root`` in place.
        kwargs: The keyword arguments as sorted ``(name, value)`` pairs.
    """

    function: Callable[..., None]
    kwargs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def of(cls, function: Callable[..., None], /, **kwargs: Any) -> MjcfEdit:
        """The edit ``function(root, **kwargs)``."""
        return cls(function, tuple(sorted(kwargs.items())))

    def __call__(self, root: mjcf.RootElement) -> None:
        """Applies the edit to ``root``."""
        self.function(root, **dict(self.kwargs))


def cacheable_edit(edit: Callable[[mjcf.RootElement], None] | None) -> bool:
    """Whether the model an edit makes may be cached by the edit: None or a hashable
    :class:`MjcfEdit` (arguments that are lists or dicts are not hashable)."""
    if edit is None:
        return True
    if not isinstance(edit, MjcfEdit):
        return False
    try:
        hash(edit)
    except TypeError:
        return False
    return True


@dataclass(frozen=True)
class _Form:
    kind: str
    pattern: re.Pattern[str]
    builder: Callable[[re.Match[str]], Scenario]
    usage: str


class ScenarioRegistry:
    """Parses scenario names of one domain.

    Args:
        domain: Domain name, used in error messages.
        default_set: Names of the paper's default scenario list (``--all-scenarios``).
    """

    def __init__(self, domain: str, *, default_set: tuple[str, ...] = ()) -> None:
        self.domain = domain
        self._forms: list[_Form] = []
        self._default_set = tuple(default_set)

    def register(
        self,
        kind: str,
        pattern: str,
        builder: Callable[[re.Match[str]], Scenario],
        *,
        usage: str,
    ) -> None:
        """Adds a name form.

        Args:
            kind: Short identifier of the form (unique within the registry).
            pattern: Regular expression the whole name must match.
            builder: Makes the :class:`Scenario` from the match; may raise ``ValueError``
                for values out of range.
            usage: Human text shown in errors, e.g. ``"L<j>, j in 0..5"``.

        Raises:
            ValueError: If ``kind`` is already registered.
        """
        if any(f.kind == kind for f in self._forms):
            raise ValueError(f"{self.domain}: scenario form {kind!r} is already registered")
        self._forms.append(_Form(kind, re.compile(pattern), builder, usage))

    def __contains__(self, kind: str) -> bool:
        """Whether a form of this kind is registered."""
        return any(f.kind == kind for f in self._forms)

    def unregister(self, kind: str) -> None:
        """Removes a registered form.

        Raises:
            KeyError: If no form of this kind is registered.
        """
        if kind not in self:
            raise KeyError(f"{self.domain}: no scenario form {kind!r}; registered: "
                           f"{[f.kind for f in self._forms]}")
        self._forms = [f for f in self._forms if f.kind != kind]

    @property
    def forms(self) -> tuple[str, ...]:
        """Usage strings of every registered form."""
        return tuple(f.usage for f in self._forms)

    @property
    def default_set(self) -> tuple[str, ...]:
        """The paper's default scenario names for this domain."""
        return self._default_set

    def parse(self, name: str | Scenario) -> Scenario:
        """Returns the scenario a name denotes.

        Raises:
            UnknownScenarioError: If the name matches no form, or its values are out of
                range; the message lists the valid forms.
        """
        if isinstance(name, Scenario):
            return name
        if not isinstance(name, str):
            raise UnknownScenarioError(
                f"{self.domain}: scenario must be a str, got {type(name).__name__} {name!r}"
            )
        for form in self._forms:
            match = form.pattern.fullmatch(name.strip())
            if match is None:
                continue
            try:
                return form.builder(match)
            except ValueError as err:
                raise UnknownScenarioError(
                    f"{self.domain}: bad scenario {name!r}: {err}. Valid forms: "
                    + "; ".join(self.forms)
                ) from err
        raise UnknownScenarioError(
            f"{self.domain}: unknown scenario {name!r}. Valid forms: " + "; ".join(self.forms)
        )

    __call__ = parse
