tree: missing_root
parameters: {n_probes: 3}
