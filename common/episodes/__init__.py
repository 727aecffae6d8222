"""Playing an episode: environments, policies, behaviour characterisations and rollouts.

- :mod:`~common.episodes.envs`: Atari (ALE) and gymnasium environments behind one protocol;
- :mod:`~common.episodes.maze`: the deceptive maze environment;
- :mod:`~common.episodes.policy`: the networks and the flat θ (§5.2.2);
- :mod:`~common.episodes.fast_policy`: the worker's fast Atari forward pass, beside it;
- :mod:`~common.episodes.bc`: behaviour characterisations;
- :mod:`~common.episodes.rollout`: one task played to its result;
- :mod:`~common.episodes.setup`: what a run derives from its config and seed;
- :mod:`~common.playback`: a checkpoint played back, for replay and eval.
"""
