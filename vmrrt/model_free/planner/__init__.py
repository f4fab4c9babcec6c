"""The robust visual-motor BiRRT: settings, the planner state, the pure round, device and host modes, batches,
post-processing, result.

``plan_with`` plans on an observer and raw data (model-free). ``vmrrt.plan`` (``vmrrt.app.simulate``)
builds a simulated world for a scene and calls it.
"""

from vmrrt.model_free.planner.birrt import plan_batch_with, plan_with
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import Problem, define
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.finish import finish_paths
from vmrrt.model_free.planner.state import PlannerState, Status

__all__ = ["plan_with", "plan_batch_with", "Plan", "PlannerSettings", "PlannerState", "Status", "Problem", "define",
           "finish_paths"]
