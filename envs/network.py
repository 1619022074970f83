"""Old home of the link interface and the budget model, kept so that existing imports work.

The link interface (:class:`Link`, :class:`LinkPlan`, :class:`InstantLink`, :data:`LOST`) lives in
:mod:`offbench.envs.links.interface`, the budget model (:class:`BudgetModel`,
:class:`FixedBudget`) in :mod:`offbench.envs.budget`; import them from there.
"""

from __future__ import annotations

from offbench.envs.budget import BudgetModel, FixedBudget
from offbench.envs.links.interface import LOST, InstantLink, Link, LinkPlan, LinkPlanError

__all__ = [
    "LOST",
    "LinkPlan",
    "LinkPlanError",
    "Link",
    "InstantLink",
    "BudgetModel",
    "FixedBudget",
]
