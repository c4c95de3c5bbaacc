"""Skill discovery: the ``keizoku.skills`` entry-point group, then ``KEIZOKU_SKILL_PATH``.

Two ways to add a skill, neither touching this project's code:

1. **An installed package** declares its skill classes under the entry-point group
   ``keizoku.skills`` (``[project.entry-points."keizoku.skills"] wave = "my_pkg:WaveSkill"``). The
   built-in skills are registered exactly this way in keizoku's own ``pyproject.toml``.
2. **A local directory** on ``KEIZOKU_SKILL_PATH`` (colon-separated, like ``PYTHONPATH``): each
   directory is put on ``sys.path`` and every top-level module (``*.py``) and package (a
   directory with ``__init__.py``) in it is imported; every ``Skill`` subclass it defines (or
   lists in a module-level ``SKILLS``) is registered. Names starting with ``_`` or ``test`` are
   skipped.

Entry points come first, then the path, in sorted order, so discovery is deterministic; a second
skill with a name already taken is refused (recorded in ``errors``), as is a plugin that fails
to import: one broken plugin does not take the others down, and ``keizoku skills`` shows why.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import logging
import os
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path

from keizoku.skills.base import Skill

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "keizoku.skills"
PATH_ENV = "KEIZOKU_SKILL_PATH"
BUILTIN = {  # the built-ins' entry points (pyproject.toml); used only if the install metadata is stale
    "walk": "keizoku.skills.walk:WalkSkill",
    "stand": "keizoku.skills.walk:StandSkill",
    "look_at": "keizoku.skills.walk:LookAtSkill",
}


class UnknownSkill(KeyError):
    def __init__(self, name: str, known: list[str]):
        super().__init__(name)
        self.known = known

    def __str__(self) -> str:
        return f"unknown skill {self.args[0]!r}; known: {', '.join(self.known) or 'none'}"


class SkillRegistry(Mapping[str, Skill]):
    """Skill name -> skill instance, with where each came from and what failed to load."""

    def __init__(self) -> None:
        self._skills: dict[str, Skill] = {}
        self.sources: dict[str, str] = {}
        self.errors: list[str] = []

    def __getitem__(self, name: str) -> Skill:
        try:
            return self._skills[name]
        except KeyError:
            raise UnknownSkill(name, self.names()) from None

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._skills))

    def __len__(self) -> int:
        return len(self._skills)

    def names(self) -> list[str]:
        return sorted(self._skills)

    def register(self, skill: type[Skill] | Skill, source: str, name: str | None = None) -> bool:
        """Add a skill class (or instance); False (and an error recorded) if refused."""
        obj = skill() if isinstance(skill, type) else skill
        if not isinstance(obj, Skill):
            self.errors.append(f"{source}: {skill!r} is not a keizoku.skills.base.Skill")
            return False
        key = name or obj.name
        if not key:
            self.errors.append(f"{source}: skill class {type(obj).__name__} has no name")
            return False
        if name and obj.name != name:
            log.warning("%s: entry point %r loads a skill named %r; registered as %r", source, name, obj.name, name)
        if key in self._skills:
            if type(self._skills[key]) is not type(obj):
                self.errors.append(f"{source}: skill {key!r} ignored: already registered from {self.sources[key]}")
            return False
        self._skills[key] = obj
        self.sources[key] = source
        return True


def _skills_in(module) -> list[type[Skill]]:
    listed = getattr(module, "SKILLS", None)
    if listed is not None:
        return list(listed)
    prefix = module.__name__
    return [obj for _, obj in inspect.getmembers(module, inspect.isclass)
            if issubclass(obj, Skill) and obj is not Skill and obj.name
            and (obj.__module__ == prefix or obj.__module__.startswith(prefix + "."))]


def _local_modules(directory: Path) -> list[str]:
    names = []
    for p in sorted(directory.iterdir()):
        if p.name.startswith(("_", ".", "test")):
            continue
        if p.is_file() and p.suffix == ".py":
            names.append(p.stem)
        elif p.is_dir() and (p / "__init__.py").is_file():
            names.append(p.name)
    return names


def discover(path: str | None = None, entry_points: bool = True) -> SkillRegistry:
    """Find every skill.

    Args:
        path: the local plugin path (default: the ``KEIZOKU_SKILL_PATH`` environment variable).
        entry_points: also load the ``keizoku.skills`` entry points (the built-ins among them).
    """
    reg = SkillRegistry()
    if entry_points:
        eps = sorted(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)
        for ep in eps:
            source = f"entry point {ep.name} = {ep.value}"
            try:
                reg.register(ep.load(), source, name=ep.name)
            except Exception as exc:  # noqa: BLE001 - a broken plugin is reported, not fatal
                reg.errors.append(f"{source}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        stale = [n for n in BUILTIN if n not in reg]
        if stale:
            log.warning("built-in skills %s are missing from the %s entry points (stale install metadata: "
                        "reinstall with `pip install -e .`); loading them directly", stale, ENTRY_POINT_GROUP)
            for n in stale:
                module, attr = BUILTIN[n].split(":")
                reg.register(getattr(importlib.import_module(module), attr), f"built-in {BUILTIN[n]}", name=n)
    text = os.environ.get(PATH_ENV, "") if path is None else path
    for entry in [e for e in text.split(os.pathsep) if e]:
        directory = Path(entry).expanduser().resolve()
        if not directory.is_dir():
            reg.errors.append(f"{PATH_ENV}: {entry} is not a directory")
            continue
        if str(directory) not in sys.path:
            sys.path.insert(0, str(directory))
        for modname in _local_modules(directory):
            source = f"{directory / modname}"
            try:
                module = importlib.import_module(modname)
                for cls in _skills_in(module):
                    reg.register(cls, source)
            except Exception as exc:  # noqa: BLE001
                reg.errors.append(f"{source}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    for e in reg.errors:
        log.warning("skill discovery: %s", e)
    return reg


_cache: dict[tuple[str, bool], SkillRegistry] = {}


def registry(refresh: bool = False) -> SkillRegistry:
    """The registry for the current ``KEIZOKU_SKILL_PATH`` (cached per value of it)."""
    key = (os.environ.get(PATH_ENV, ""), True)
    if refresh or key not in _cache:
        _cache[key] = discover()
    return _cache[key]
