"""Training entry points: models of the perception stack fitted on simulated datasets."""
