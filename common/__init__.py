"""nsres core, in layers that import downwards only (``pyproject.toml``'s import-linter
contracts hold them):

- :mod:`common.analysis`: run folders as numbers (groups, bands, sweeps, statistics);
- :mod:`common.local`: Algorithm 1 with every episode played in this process, and
  :mod:`common.playback`: a checkpoint played back (replay, eval);
- :mod:`common.bus` and :mod:`common.wire`: the transport (zenoh) and the messages;
- :mod:`common.storage`: the archive, its file, checkpoints and the run folder;
- :mod:`common.episodes`: environments, policies, BCs and playing an episode;
- :mod:`common.protocols`: transport-free protocols the services wire to the bus;
- :mod:`common.algorithm`: NSR-ES itself (eqs. 3–6), plain numpy;
- :mod:`common.config` and :mod:`common.limits`: the experiment's settings and their bounds.

Only :mod:`common.bus` imports zenoh.
"""
