"""Stage plugins: found through the ``dancestream.stages`` entry-point group, loaded lazily.

Built-in stages are registered exactly like a third party's (see pyproject.toml); a script may
also call :func:`register` at run time.
"""
from __future__ import annotations

from importlib.metadata import entry_points

from dancestream.engine.stage import Stage
from dancestream.errors import GraphError

GROUP = "dancestream.stages"
_runtime: dict[str, type[Stage]] = {}


def register(name: str, cls: type[Stage]) -> None:
    """Register a stage class under ``name`` for this process (overrides an entry point)."""
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise GraphError(f"stage {name!r}: {cls!r} is not a dancestream Stage subclass")
    _runtime[name] = cls


def available() -> list[str]:
    """Names of all known stages (entry points and run-time registrations)."""
    return sorted({ep.name for ep in entry_points(group=GROUP)} | set(_runtime))


def load(name: str) -> type[Stage]:
    """The stage class registered as ``name``; a one-line :class:`GraphError` otherwise."""
    if name in _runtime:
        return _runtime[name]
    eps = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not eps:
        raise GraphError(f"unknown stage {name!r}; available: {', '.join(available()) or 'none'}")
    try:
        cls = eps[0].load()
    except Exception as e:  # noqa: BLE001 - any import failure of a plugin
        raise GraphError(f"stage plugin {name!r} ({eps[0].value}) failed to load: {type(e).__name__}: {e}") from None
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise GraphError(f"stage plugin {name!r} ({eps[0].value}) is not a dancestream Stage subclass")
    return cls


def create(name: str, params: dict | None = None) -> Stage:
    """Instantiate stage ``name`` with its graph parameters."""
    cls = load(name)
    try:
        stage = cls(**(params or {}))
    except TypeError as e:
        raise GraphError(f"stage {name!r}: bad parameters: {e}") from None
    if not stage.name:
        stage.name = name  # type: ignore[misc]
    return stage
