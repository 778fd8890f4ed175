# Dressing on the embedded simulator: a UR5e with MOE over a simulated adult arm under a loose
# gown; the wrist D405 is rendered; the add-on wrist F/T sensor is modelled.
# `moecare run dressing` picks it (the tree names it); `--config` overrides.
extends: sim.yaml           # the default simulator config; only what differs is below
rig:
  home_position_m: [0.45, 0.0, 0.38]   # lower than the head's: the probes travel at this height
subject:
  kind: arm                 # head | arm | mesh (with `mesh: PATH`, metres)
  cover: gown               # hair | gown | none (default: gown for arms, hair for heads and meshes)
  pose:                     # the arm along the base's y axis, the elbow 0.5 m in front of the
    position_m: [0.5, 0.0, 0.165]   # base: the whole arm and beyond the hand within reach
    rpy_rad: [0.0, 0.0, 1.5707963]
perception:
  task: dressing
  # The tip rule's contacts, not the network's: too few of the network's contact points
  # per probe to place the bending arm prior.
  contact: tip
  contact_offset: null      # no hair: the arm under the gown is reconstructed as touched
  surface:
    # Down onto the arm's ridge at stations along its axis as registered, outward from the
    # elbow (perception/arm_probes.py): the variance's choice sends probes where the bend,
    # still unknown, puts the forearm's sides and the prior's rounded ends, and they miss.
    selection: {strategy: arm_axis}
    # The arm lies about as placed (its support): the placement's rotation spread about the
    # nominal pose, tighter than the default's; with the default a flank touch beside the
    # forearm was taken for a forearm rolled down, not a straighter bend.
    registration: {rotation_sigma_rad: 0.15}
