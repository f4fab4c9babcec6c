"""The robust visual-motor BiRRT: settings, trees, the batched round kernel, post-processing, result.

``plan_with`` plans on an observer and raw data (model-free); ``plan`` builds a simulated world for
a scene and calls it (``vmrrt.planner.simulate``, the only planner file that touches the world).
"""

from vmrrt.planner.birrt import plan_with, solve
from vmrrt.planner.plan import Plan
from vmrrt.planner.problem import Problem, define, teach
from vmrrt.planner.settings import PlannerSettings
from vmrrt.planner.shortcut import shortcut
from vmrrt.planner.simulate import plan
from vmrrt.planner.tree import Tree

__all__ = ["plan", "plan_with", "solve", "Plan", "PlannerSettings", "Problem", "define", "teach", "shortcut", "Tree"]
