"""Pure computation for MOE-Care: keypoints, ARAP shape, contacts, GP surfaces, reconstruction.

This package imports nothing of the application (no py_trees, no rig backend).
"""
