"""A name -> builder registry (jumanji / gymnax ``register`` + ``make``), shared by policies and filters.

Built-in entries are registered when their registry module is imported; a user's own entries join
with ``register`` (in-process), or from an installed package through an entry point of the
registry's group, e.g. in that package's ``pyproject.toml``::

    [project.entry-points."steam_jax.policies"]
    my-policy = "my_package.steam:register"      # a function, called once, that calls register(...)

Entry points are loaded the first time a name is missing or the names are listed, so a plain
``import`` never scans the installed packages.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Generic, TypeVar

E = TypeVar("E")


class Registry(Generic[E]):
    """Entries of one kind by name (``E`` carries the builder and what is known about it)."""

    def __init__(self, kind: str, group: str):
        self.kind = kind  # 'policy' / 'action filter', for messages
        self.group = group  # entry-point group of installed plugins
        self._entries: dict[str, E] = {}
        self._aliases: dict[str, str] = {}  # other spellings, accepted but not listed
        self._plugins_loaded = False

    def add(self, name: str, entry: E, *, replace: bool = False) -> None:
        if not isinstance(name, str) or not name or name != name.strip():
            raise ValueError(f"a {self.kind} name must be a non-empty string without outer spaces, got {name!r}")
        if (name in self._entries or name in self._aliases) and not replace:
            raise ValueError(f"{self.kind} {name!r} is already registered; pass replace=True to replace it")
        self._aliases.pop(name, None)
        self._entries[name] = entry

    def add_alias(self, alias: str, name: str) -> None:
        if alias in self._entries or alias in self._aliases:
            raise ValueError(f"{self.kind} {alias!r} is already registered")
        self._aliases[alias] = name

    def remove(self, name: str) -> None:
        if name not in self._entries:
            raise ValueError(f"{self.kind} {name!r} is not registered")
        del self._entries[name]
        self._aliases = {a: n for a, n in self._aliases.items() if n != name}

    def canonical(self, name: str) -> str:
        """``name``, or the name an alias stands for; ValueError listing the names if unknown."""
        name = self._aliases.get(name, name)
        if name not in self._entries:
            self._load_plugins()
            name = self._aliases.get(name, name)
        if name not in self._entries:
            raise ValueError(f"unknown {self.kind} {name!r}; expected one of {self.names()}")
        return name

    def get(self, name: str) -> E:
        return self._entries[self.canonical(name)]

    def names(self) -> tuple[str, ...]:
        self._load_plugins()
        return tuple(self._entries)

    def _load_plugins(self) -> None:
        if self._plugins_loaded:
            return
        self._plugins_loaded = True
        from importlib.metadata import entry_points

        for ep in entry_points(group=self.group):
            hook = ep.load()
            if callable(hook):
                hook()


def call_builder(builder: Callable[..., Any], context: dict, options: dict, what: str):
    """``builder(**options, **context')``, where ``context'`` holds the context keys the builder names
    as parameters (all of them when it takes ``**kwargs``). An option it does not take is a
    ValueError naming it, not a TypeError from deep inside."""
    try:
        sig = inspect.signature(builder)
    except (TypeError, ValueError):  # a builtin without a signature: pass only the options
        return builder(**options)
    params = sig.parameters
    var_kw = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    named = {k for k, p in params.items() if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                                         inspect.Parameter.KEYWORD_ONLY)}
    unknown = [k for k in options if k not in named and not var_kw]
    if unknown:
        raise ValueError(f"{what} takes no option(s) {unknown}; its builder accepts {sorted(named)}")
    kwargs = {k: v for k, v in context.items() if var_kw or k in named}
    return builder(**kwargs, **options)
