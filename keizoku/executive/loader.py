"""Mission loading: tree files (YAML with a JSON schema, or Python) checked at load, then built.

A mission is loaded in two steps. :func:`load_mission` reads and *checks* the file before anything
expensive happens (no simulator yet): for YAML, the schema (``keizoku/trees/mission.schema.json``),
then every skill node against the skill registry. Each problem is refused with a
:class:`TreeError`, one line naming the file, the node and the problem:

* an unknown skill, listing the known ones;
* a bad parameter: unknown, missing, or of the wrong type (its name and expected type);
* two branches of one parallel claiming the same resource (``legs``, ``head``, ...);
* a recogniser or planner that does not import.

:meth:`Mission.build` then turns it into py_trees behaviours for one run (a
:class:`MissionContext`: the skill context, the registry, the style). A Python tree is a file with
``build_tree(context: MissionContext) -> Behaviour`` (and optional ``DESCRIPTION``, ``SCENE``,
``MAX_SECONDS``); its resource claims are checked on the built tree by :func:`check_tree`, with
the same one-line messages.
"""

from __future__ import annotations

import importlib
import importlib.util
import itertools
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema
import py_trees
import yaml

from keizoku.executive import behaviours as B
from keizoku.executive import recognition as R
from keizoku.executive.common import DEFAULT_MAX_SECONDS, Style, parallel_policy
from keizoku.executive.plugins import SkillRegistry, UnknownSkill, registry
from keizoku.skills.base import ParameterError, SkillBehaviour, SkillContext, expand_resources
from keizoku.trees import SCHEMA_PATH, find_mission

SCHEMA_ID = "keizoku.mission/1"
STOP_CLAIMS = frozenset({"legs", "base"})


class TreeError(ValueError):
    """A tree refused at load; ``str()`` is one line: ``FILE: node LABEL: PROBLEM``."""


@lru_cache(maxsize=1)
def _validator() -> jsonschema.protocols.Validator:
    schema = json.loads(SCHEMA_PATH.read_text())
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _short(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def import_object(spec: str) -> Any:
    """``package.module:attribute`` -> the attribute."""
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"{spec!r} is not of the form module:callable")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------------------------------
# The mission and what building it needs
# ---------------------------------------------------------------------------------------------


@dataclass
class MissionContext:
    """What a tree is built with.

    Attributes:
        skill_context: what skills and generic behaviours use (controller, world model, clock).
        skills: the skill registry.
        style: ``during`` (recognise while moving) or ``stop`` (stop and recognise).
        source: the tree file, for error messages.
    """

    skill_context: SkillContext
    skills: SkillRegistry
    style: Style = Style.DURING
    source: str = "<tree>"

    @property
    def clock(self):
        return self.skill_context.clock

    def skill(self, skill: str, name: str | None = None, **params: Any) -> py_trees.behaviour.Behaviour:
        """A skill node; unknown skill or bad parameter -> :class:`TreeError`."""
        label = name or skill
        try:
            return self.skills[skill].make_behaviour(name=label, context=self.skill_context, **params)
        except (UnknownSkill, ParameterError) as exc:
            raise TreeError(f"{self.source}: node {label!r}: {exc}") from None

    def approach(self, name: str, target: str, recogniser: R.Recogniser | None = None, skill: str = "walk",
                 params: Mapping[str, Any] | None = None, planner: R.StancePlanner | None = None,
                 latency: float = 0.5, initial_goal: R.Pose2D | None = None, style: str | None = None,
                 verify: bool = True) -> py_trees.behaviour.Behaviour:
        """A recognise-and-approach subtree in the run's style (or ``style``)."""
        params = dict(params or {})
        if "goal" in params:
            raise TreeError(f"{self.source}: node {name!r}: an approach sets the goal itself; remove 'goal'")
        loco = self.skills[skill]
        try:
            loco.validate({**params, "goal": (0.0, 0.0, 0.0)})
        except ParameterError as exc:
            raise TreeError(f"{self.source}: node {name!r}: {exc}") from None

        def locomotion(node_name: str, goal: R.StanceGoal) -> py_trees.behaviour.Behaviour:
            return loco.make_behaviour(name=node_name, context=self.skill_context, goal=goal, **params)

        kwargs: dict[str, Any] = dict(target=target, planner=planner, latency=latency, initial_goal=initial_goal)
        node = R.approach(name=name, context=self.skill_context, style=Style(style or self.style),
                          locomotion=locomotion, recogniser=recogniser or R.WorldModelTarget(target),
                          verify=verify, **kwargs)
        return node


@dataclass
class Mission:
    """A loaded, checked mission tree."""

    name: str
    path: Path
    kind: str  # "yaml" | "python"
    description: str = ""
    scene: str | None = None
    max_seconds: float = DEFAULT_MAX_SECONDS
    document: dict | None = None
    module: Any = None
    skills: SkillRegistry = field(default_factory=SkillRegistry)

    @property
    def source(self) -> str:
        return _short(self.path)

    @classmethod
    def from_function(cls, build_tree: Any, name: str = "mission", description: str = "", scene: str | None = None,
                      max_seconds: float = DEFAULT_MAX_SECONDS, skills: SkillRegistry | None = None) -> "Mission":
        """A mission from a ``build_tree(context)`` function (tests, programs embedding the runner)."""
        import types

        module = types.SimpleNamespace(build_tree=build_tree)
        path = Path(f"<{getattr(build_tree, '__qualname__', name)}>")
        return cls(name=name, path=path, kind="python", description=description, scene=scene,
                   max_seconds=float(max_seconds), module=module, skills=skills or registry())

    def build(self, context: MissionContext) -> py_trees.behaviour.Behaviour:
        """Fresh behaviours for one run; resource claims checked on the result."""
        context.source = self.source
        if self.kind == "yaml":
            root = _Builder(self.source, context).build(self.document["root"], "root")
        else:
            root = self.module.build_tree(context)
            if not isinstance(root, py_trees.behaviour.Behaviour):
                raise TreeError(f"{self.source}: build_tree returned {type(root).__name__}, not a py_trees behaviour")
        check_tree(root, self.source)
        return root


def load_mission(name_or_path: str | Path, skills: SkillRegistry | None = None) -> Mission:
    """Load and check a mission by name (``keizoku/trees/NAME.yaml|.py``) or path."""
    path = find_mission(name_or_path)
    skills = skills if skills is not None else registry()
    if path.suffix == ".py":
        return _load_python(path, skills)
    return _load_yaml(path, skills)


def _load_python(path: Path, skills: SkillRegistry) -> Mission:
    src = _short(path)
    spec = importlib.util.spec_from_file_location(f"keizoku_tree_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001
        raise TreeError(f"{src}: cannot import the tree: {type(exc).__name__}: {exc}") from None
    if not callable(getattr(module, "build_tree", None)):
        raise TreeError(f"{src}: a Python tree must define build_tree(context)")
    doc = (module.__doc__ or "").strip().splitlines()
    return Mission(name=getattr(module, "NAME", path.stem), path=path, kind="python",
                   description=getattr(module, "DESCRIPTION", doc[0] if doc else ""),
                   scene=getattr(module, "SCENE", None),
                   max_seconds=float(getattr(module, "MAX_SECONDS", DEFAULT_MAX_SECONDS)), module=module, skills=skills)


def _load_yaml(path: Path, skills: SkillRegistry) -> Mission:
    src = _short(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise TreeError(f"{src}: not valid YAML{where}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(doc, dict):
        raise TreeError(f"{src}: a tree file must be a mapping with schema, name and root")
    errors = sorted(_validator().iter_errors(doc), key=lambda e: (-len(e.absolute_path), str(e.message)))
    if errors:
        raise TreeError(_schema_message(src, doc, errors[0]))
    _Checker(src, skills).check(doc["root"], "root")
    return Mission(name=doc["name"], path=path, kind="yaml", description=doc.get("description", ""),
                   scene=doc.get("scene"), max_seconds=float(doc.get("max_seconds", DEFAULT_MAX_SECONDS)),
                   document=doc, skills=skills)


def _label(node: Mapping, path: str) -> str:
    name = node.get("name") if isinstance(node, Mapping) else None
    if name:
        return repr(name)
    if isinstance(node, Mapping) and node.get("type") == "skill" and node.get("skill"):
        return f"{node['skill']!r} at {path}"
    return path


def _schema_message(src: str, doc: dict, error: jsonschema.ValidationError) -> str:
    node, node_path, rest = None, "", []
    cur: Any = doc
    path = ""
    for part in error.absolute_path:
        if isinstance(cur, Mapping) and "type" in cur and path:
            node, node_path, rest = cur, path, []
        path = f"{path}[{part}]" if isinstance(part, int) else (f"{path}.{part}" if path else str(part))
        rest.append(part)
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            break
    if isinstance(cur, Mapping) and "type" in cur:
        node, node_path, rest = cur, path, []
    msg = error.message
    if error.validator == "enum" and rest == ["type"]:
        msg = f"unknown node type {error.instance!r}; known: {', '.join(error.validator_value)}"
    elif rest:
        msg = f"{'.'.join(str(r) for r in rest)}: {msg}"
    if node is None:
        return f"{src}: {path or 'document'}: {msg}"
    return f"{src}: node {_label(node, node_path)}: {msg}"


# ---------------------------------------------------------------------------------------------
# Load-time checks on the YAML document
# ---------------------------------------------------------------------------------------------


class _Checker:
    def __init__(self, source: str, skills: SkillRegistry):
        self.source, self.skills = source, skills

    def error(self, node: Mapping, path: str, problem: str) -> TreeError:
        return TreeError(f"{self.source}: node {_label(node, path)}: {problem}")

    def check(self, node: Mapping, path: str) -> frozenset[str]:
        """Check ``node`` and its subtree; return the resources it claims."""
        t = node["type"]
        if t == "skill":
            try:
                skill = self.skills[node["skill"]]
                skill.validate(node.get("params") or {})
            except (UnknownSkill, ParameterError) as exc:
                raise self.error(node, path, str(exc)) from None
            return expand_resources(skill.resources)
        if t == "approach":
            params = dict(node.get("params") or {})
            if "goal" in params:
                raise self.error(node, path, "an approach sets the goal itself; remove 'goal' from params")
            try:
                skill = self.skills[node.get("skill", "walk")]
                skill.validate({**params, "goal": (0.0, 0.0, 0.0)})
            except (UnknownSkill, ParameterError) as exc:
                raise self.error(node, path, str(exc)) from None
            for key in ("recogniser", "planner"):
                spec = node.get(key)
                if isinstance(spec, str):
                    try:
                        obj = import_object(spec)
                    except Exception as exc:  # noqa: BLE001
                        raise self.error(node, path, f"{key} {spec!r} cannot be imported: "
                                                     f"{type(exc).__name__}: {exc}") from None
                    if not callable(obj):
                        raise self.error(node, path, f"{key} {spec!r} is not callable")
            return expand_resources(skill.resources)
        if t == "stop":
            return STOP_CLAIMS
        if "child" in node:
            return self.check(node["child"], f"{path}.child")
        claims = [self.check(c, f"{path}.children[{i}]") for i, c in enumerate(node["children"])]
        if t == "parallel":
            names = [_name_of(c) for c in node["children"]]
            for want in node.get("selected", []):
                if want not in names:
                    raise self.error(node, path, f"selected child {want!r} is not one of its children "
                                                 f"({', '.join(names)})")
            if node.get("policy", "all") == "selected" and not node.get("selected"):
                raise self.error(node, path, "policy 'selected' needs a 'selected' list of child names")
            for (i, a), (j, b) in itertools.combinations(enumerate(claims), 2):
                common = a & b
                if common:
                    raise self.error(node, path, f"parallel branches {names[i]!r} and {names[j]!r} both claim "
                                                 f"{', '.join(sorted(common))}")
        return frozenset().union(*claims)


def _name_of(node: Mapping) -> str:
    return node.get("name") or (node.get("skill") if node["type"] == "skill" else node["type"])


# ---------------------------------------------------------------------------------------------
# Building behaviours from the YAML document
# ---------------------------------------------------------------------------------------------


class _Builder:
    def __init__(self, source: str, context: MissionContext):
        self.source, self.ctx = source, context

    def build(self, node: Mapping, path: str) -> py_trees.behaviour.Behaviour:
        t = node["type"]
        name = _name_of(node)
        sc = self.ctx.skill_context
        if t == "skill":
            return self.ctx.skill(node["skill"], name=name, **(node.get("params") or {}))
        if t == "approach":
            rec = node.get("recogniser")
            planner = node.get("planner")
            if isinstance(planner, Mapping):
                planner = R.StandOff(float(planner.get("standoff", 0.6)))
            elif isinstance(planner, str):
                planner = import_object(planner)
            goal = node.get("initial_goal")
            return self.ctx.approach(name=name, target=node["target"],
                                     recogniser=import_object(rec) if rec else None, skill=node.get("skill", "walk"),
                                     params=node.get("params"), planner=planner,
                                     latency=float(node.get("latency", 0.5)),
                                     initial_goal=tuple(goal) if goal else None, style=node.get("style"),
                                     verify=bool(node.get("verify", True)))
        if t == "stop":
            return B.StopLocomotion(name=name, context=sc)
        if "child" in node:
            child = self.build(node["child"], f"{path}.child")
            if t == "retry":
                return py_trees.decorators.Retry(name=name, child=child, num_failures=int(node["attempts"]))
            if t == "repeat":
                return py_trees.decorators.Repeat(name=name, child=child, num_success=int(node["count"]))
            if t == "timeout":
                return B.Timeout(name=name, child=child, duration=float(node["seconds"]), clock=sc.clock)
            if t == "fall_guard":
                return B.FallGuard(name=name, child=child, context=sc)
            if t == "thermal_guard":
                return B.ThermalGuard(name=name, child=child, context=sc, limit_c=float(node.get("limit_c", 95.0)),
                                      horizon_s=float(node.get("horizon_s", 60.0)), policy=node.get("policy", "fail"),
                                      slow_scale=float(node.get("slow_scale", 0.5)))
            raise TreeError(f"{self.source}: node {_label(node, path)}: {t} takes children, not a child")
        children = [self.build(c, f"{path}.children[{i}]") for i, c in enumerate(node["children"])]
        if t == "sequence":
            return py_trees.composites.Sequence(name=name, memory=bool(node.get("memory", True)), children=children)
        if t == "selector":
            return py_trees.composites.Selector(name=name, memory=bool(node.get("memory", False)), children=children)
        if t == "parallel":
            wanted = node.get("selected", [])
            selected = [c for c in children if c.name in wanted]
            policy = parallel_policy(node.get("policy", "all"), selected, bool(node.get("synchronise", False)))
            return py_trees.composites.Parallel(name=name, policy=policy, children=children)
        raise TreeError(f"{self.source}: node {_label(node, path)}: unknown node type {t!r}")


# ---------------------------------------------------------------------------------------------
# Checks on a built tree (Python trees; YAML trees pass them by construction)
# ---------------------------------------------------------------------------------------------


def claims_of(node: py_trees.behaviour.Behaviour) -> frozenset[str]:
    """Every resource unit claimed in ``node``'s subtree."""
    out: set[str] = set()
    for n in node.iterate():
        if isinstance(n, SkillBehaviour):
            out |= expand_resources(n.resources)
        elif isinstance(n, B.StopLocomotion):
            out |= STOP_CLAIMS
    return frozenset(out)


def check_tree(root: py_trees.behaviour.Behaviour, source: str = "<tree>") -> None:
    """Refuse parallels whose branches claim the same resource (one-line :class:`TreeError`)."""
    for node in root.iterate():
        if isinstance(node, py_trees.composites.Parallel):
            claims = [claims_of(c) for c in node.children]
            for (i, a), (j, b) in itertools.combinations(enumerate(claims), 2):
                common = a & b
                if common:
                    raise TreeError(f"{source}: node {node.name!r}: parallel branches {node.children[i].name!r} "
                                    f"and {node.children[j].name!r} both claim {', '.join(sorted(common))}")


def describe_missions() -> list[tuple[str, str, str, str]]:
    """(name, kind, scene, description) for every mission in ``keizoku/trees``; bad files say why."""
    from keizoku.trees import mission_files

    rows = []
    for name, path in mission_files().items():
        try:
            m = load_mission(path)
            rows.append((name, m.kind, m.scene or "-", m.description))
        except (TreeError, ValueError) as exc:
            rows.append((name, path.suffix.lstrip("."), "-", f"(does not load: {exc})"))
    return rows

