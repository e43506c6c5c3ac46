"""One scripted expert per task (privileged planners emitting discrete commands); see base.py."""

from __future__ import annotations

from armdata.envs.base import ArmEnv
from armdata.experts.base import Expert
from armdata.experts.delayed_reach import DelayedReachExpert
from armdata.experts.dynamic_obstacles import DynamicObstaclesExpert
from armdata.experts.grasp import GraspExpert
from armdata.experts.path_planning import PathPlanningExpert

EXPERTS: dict[str, type[Expert]] = {
    "grasp": GraspExpert,
    "path_planning": PathPlanningExpert,
    "dynamic_obstacles": DynamicObstaclesExpert,
    "delayed_reach": DelayedReachExpert,
}


def make_expert(env: ArmEnv) -> Expert:
    name = env.config.task.name
    if name not in EXPERTS:
        raise ValueError(f"no expert for task {name!r}; experts exist for: {', '.join(EXPERTS)}")
    return EXPERTS[name](env)


__all__ = ["EXPERTS", "Expert", "make_expert"]
