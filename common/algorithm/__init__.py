"""NSR-ES (Conti et al. 2018) as the thesis states it, in plain numpy: no torch, no transport.

- :mod:`~common.algorithm.tasks`: a task, one episode of θ ± σε;
- :mod:`~common.algorithm.noise`: the shared noise table ε is sliced from;
- :mod:`~common.algorithm.shaping`: centred ranks and (rank(F) + rank(N)) / 2 (eq. 3);
- :mod:`~common.algorithm.novelty`: KNN (eq. 5) and LID (eq. 6);
- :mod:`~common.algorithm.strategy`: the state, eq. 4's selection, ask and tell;
- :mod:`~common.algorithm.loop`: Algorithm 1 over a backend that plays the episodes.
"""
