"""What a run keeps on disk: the archive and its file, the sequence index, checkpoints and
the run folder."""
