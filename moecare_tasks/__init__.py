"""MOE-Care Tasks: the behaviour-tree task application around the MOE soft end-effector."""

__version__ = "0.1.0"
