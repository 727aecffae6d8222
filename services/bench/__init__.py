"""``nsres bench``: the project's performance goals, each measured beside its reference.

One module per group of figures (``worker``, ``scaling``, ``master``, ``archive``, ``bus``,
and the load rig ``scale``), :mod:`services.bench.report` for the figures, the sizes and
the output, and :mod:`services.bench.main` for the command; ``nsres bench`` takes
``configure`` and ``run`` from here.
"""

from services.bench.main import configure, run

__all__ = ["configure", "run"]
