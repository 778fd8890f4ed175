# Dressing on the embedded simulator: a UR5e with MOE over a simulated adult arm under a loose
# gown; the wrist D405 is rendered; the add-on wrist F/T sensor is modelled.
# `moecare run dressing` picks it (the tree names it); `--config` overrides.
extends: sim.yaml           # the default simulator config; only what differs is below
subject:
  kind: arm                 # head | arm | mesh (with `mesh: PATH`, metres)
  gown: true
perception:
  task: dressing
  # The tip rule's contacts, not the network's: too few of the network's contact points
  # per probe to place the bending arm prior.
  contact: tip
  contact_offset: null      # no hair: the arm under the gown is reconstructed as touched
