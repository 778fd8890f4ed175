"""py_trees skills for MOE-Care trees, one module per family; importing this registers them."""

from skills import care, care_plans, dressing, force, io, motion, perception
from skills.base import REGISTRY, Param, Skill, SkillContext, get_skill

__all__ = [
    "REGISTRY",
    "Param",
    "Skill",
    "SkillContext",
    "care",
    "care_plans",
    "dressing",
    "force",
    "get_skill",
    "io",
    "motion",
    "perception",
]
