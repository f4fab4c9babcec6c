"""The robust visual-motor BiRRT: settings, trees, the batched round kernel, post-processing, result.

``plan_with`` plans on an observer and raw data (model-free). ``vmrrt.plan`` (``vmrrt.app.simulate``)
builds a simulated world for a scene and calls it.
"""

from vmrrt.model_free.planner.birrt import plan_with, solve
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import Problem, define
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.shortcut import shortcut
from vmrrt.model_free.planner.tree import Tree

__all__ = ["plan_with", "solve", "Plan", "PlannerSettings", "Problem", "define", "shortcut", "Tree"]
