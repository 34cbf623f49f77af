"""The scripted expert of a registered task, one dispatch over the expert families: the waypoint
expert of the cube tasks (:mod:`equiform.sim.experts`), the nut and two-arm experts, the planning
expert of Push-T."""

from __future__ import annotations

from equiform.sim import pusht
from equiform.sim.experts import EXPERT_PLANS, Expert, WaypointExpert
from equiform.sim.pusht_expert import PushTExpert


def make_expert(task: str) -> Expert:
    """The scripted expert of a registered task: :class:`WaypointExpert` for the cube tasks,
    :class:`~equiform.sim.nut_experts.NutExpert` for the nut tasks and
    :class:`~equiform.sim.two_arm.TwoArmExpert` for the two-arm tasks and the planning expert of
    Push-T (:mod:`equiform.sim.pusht_expert`).

    Raises:
        KeyError: a task without a scripted expert (the message lists those that have one).
    """
    if task in EXPERT_PLANS:
        return WaypointExpert(task)
    if pusht.is_pusht(task):
        return PushTExpert()
    # deferred: both modules import robosuite's models, which the cube and Push-T experts do not need
    from equiform.sim.nut_experts import NUT_PLANS, NutExpert
    from equiform.sim.two_arm import (  # deferred: imports robosuite / MuJoCo (the sim extra)
        TWO_ARM_PLANS,
        TwoArmExpert,
    )

    if task in NUT_PLANS:
        return NutExpert(task)
    if task in TWO_ARM_PLANS:
        return TwoArmExpert(task)
    known = sorted([*EXPERT_PLANS, *NUT_PLANS, *TWO_ARM_PLANS])
    raise KeyError(f"no scripted expert for task {task!r}; experts exist for: {', '.join(known)}")
