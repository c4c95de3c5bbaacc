"""Recognisers of the mission's targets, from sensor data only (issue 7; thesis ch. 6 §2-3).

* ``door``/``door_hinge`` from the accumulated cloud (:mod:`.door`): wall and door planes, the
  lever handle standing off the door face;
* ``valve`` from the accumulated cloud (:mod:`.valve`): plane + circle fit on the wheel's ring;
* ``box`` from the head camera (:mod:`.box`): checkerboard corners + PnP with the camera model,
  checked against the depth image.

Each is a pure function over arrays (``detect_door``, ``detect_valve``, ``detect_box``) plus a
thin :class:`~keizoku.world_model.estimator.Estimator` (:mod:`.estimators`) that runs it
repeatedly while the robot moves, fuses the detections (:mod:`.fusion`) and writes world
``targets``. Target frames and the object models are in :mod:`.models`.

Wiring (the runner's composition, after localization and the map builder)::

    for est in recognition_estimators():
        runner.add_estimator(est)
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from keizoku.skills.recognition.box import BoxDetection, BoxParams, detect_box
from keizoku.skills.recognition.door import DoorDetection, DoorParams, detect_door
from keizoku.skills.recognition.estimators import (
    BoxRecogniser,
    DoorRecogniser,
    SearchRegion,
    ValveRecogniser,
    write_targets,
)
from keizoku.skills.recognition.fusion import TargetMap, TargetTrack
from keizoku.skills.recognition.models import target_radius
from keizoku.skills.recognition.valve import ValveDetection, ValveParams, detect_valve
from keizoku.world_model.estimator import Estimator

KINDS = ("door", "valve", "box")


def recognition_estimators(scene_objects: Iterable[str] | Mapping[str, object] | None = None,
                           regions: Mapping[str, object] | None = None) -> list[Estimator]:
    """The recognisers to add to a runner, in a fixed order (door, valve, box).

    Args:
        scene_objects: which kinds of object the mission expects: an iterable of names, or a
            mapping whose *keys* are names (``SceneInfo.objects`` is one: only its role names are
            looked at, never a pose). A name selects a recogniser when it is or starts with
            ``door``, ``valve`` or ``box``. None: all three.
        regions: kind -> where the mission expects it (``SearchRegion`` or ``((x, y), radius)``,
            map frame, metres; a mission's ``TARGET_REGIONS``): the cloud recognisers (door,
            valve) search only there. Kinds left out, and the camera's box, search everywhere.

    Returns:
        New estimators; each writes its ids into world ``targets``.

    Raises:
        ValueError: a region of an unknown kind, or one that is not ((x, y), radius > 0).
    """
    if scene_objects is None:
        kinds = set(KINDS)
    else:
        names = list(scene_objects.keys()) if isinstance(scene_objects, Mapping) else list(scene_objects)
        kinds = {k for k in KINDS for n in names if str(n).startswith(k)}
    parsed = {}
    for kind, spec in (regions or {}).items():
        if kind not in ("door", "valve"):
            raise ValueError(f"no search region for {kind!r}: only the cloud recognisers (door, valve) take one")
        parsed[kind] = SearchRegion.of(spec)
    make = {"door": DoorRecogniser, "valve": ValveRecogniser, "box": BoxRecogniser}
    out = []
    for k in KINDS:
        if k in kinds:
            est = make[k]()
            if k in parsed:
                est.region = parsed[k]
            out.append(est)
    return out


__all__ = [
    "KINDS",
    "SearchRegion",
    "BoxDetection",
    "BoxParams",
    "BoxRecogniser",
    "DoorDetection",
    "DoorParams",
    "DoorRecogniser",
    "TargetMap",
    "TargetTrack",
    "ValveDetection",
    "ValveParams",
    "ValveRecogniser",
    "detect_box",
    "detect_door",
    "detect_valve",
    "recognition_estimators",
    "target_radius",
    "write_targets",
]
