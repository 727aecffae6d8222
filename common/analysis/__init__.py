"""Run folders as numbers: groups of repeats, the thesis' curves, sweeps, the maze's
quality-diversity metrics and the statistics that compare arms. Nothing here draws or
touches the bus."""
