"""The MOE simulator: soft tendon-driven finger mechanics, rigid objects as signed distance
fields, the contact dataset, and (elsewhere in this package) subjects, camera and the sim rig."""
