tree: unknown_top_key
parameter: {n_probes: 3}
root: {skill: move_home}
