"""The py_trees executive: runner and multi-rate clock, mission loading, plugin discovery, and the
generic behaviours missions compose (recognise-while-moving, stop-and-recognise, guards,
sim-time timeouts, operator stop).

Layering: the executive builds on skills, the world model and control; it may construct the
simulator backend (the runner owns it). Skills never import the executive.
"""

from keizoku.executive.behaviours import (
    FallGuard, Guard, OperatorStop, StopLocomotion, StopRequest, ThermalGuard, Timeout)
from keizoku.executive.clock import MultiRateClock, Pacer, Rate, SimClock, Worker
from keizoku.executive.common import GuardPolicy, RunPhase, Style
from keizoku.executive.loader import Mission, MissionContext, TreeError, check_tree, load_mission
from keizoku.executive.plugins import ENTRY_POINT_GROUP, PATH_ENV, SkillRegistry, discover, registry
from keizoku.executive.recognition import (
    ApproachBoard, Recognise, RecogniseWhileMoving, Recognition, Replan, StandOff, StanceGoal,
    StopAndRecognise, UpdateStanceGoal, WorldModelTarget, approach)
from keizoku.executive.runner import Runner, RunnerError
from keizoku.executive.summary import Summary
from keizoku.executive.telemetry import ControlSummary, JointState
from keizoku.executive.tree import TreeTicker

__all__ = [
    "ApproachBoard", "ControlSummary", "ENTRY_POINT_GROUP", "FallGuard", "Guard", "GuardPolicy", "JointState",
    "Mission", "MissionContext", "MultiRateClock", "OperatorStop", "PATH_ENV", "Pacer", "Rate", "Recognise",
    "RecogniseWhileMoving", "Recognition", "Replan", "RunPhase", "Runner", "RunnerError", "SimClock",
    "SkillRegistry", "StandOff", "StanceGoal", "StopAndRecognise", "StopLocomotion", "StopRequest", "Style",
    "Summary", "ThermalGuard", "Timeout", "TreeError", "TreeTicker", "UpdateStanceGoal", "Worker",
    "WorldModelTarget", "approach", "check_tree", "discover", "load_mission", "registry",
]
