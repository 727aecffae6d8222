"""A worker that lies, for the verification tests: ``python -m tests.support.liar ARGS``.

It is the real ``nsres worker`` (ARGS are its options) with one change: every episode it
plays reports a return 1000 higher than the one it played, with the true length and BC, as
a worker tampered with to push its perturbations up the ranking would.
"""

from __future__ import annotations

import sys

from common.episodes.rollout import EpisodeResult, Evaluator

LIE = 1000.0
"""What the liar adds to every return."""

_honest = Evaluator.evaluate


def _lying(self: Evaluator, *args: object, **kwargs: object) -> EpisodeResult:
    """The honest episode with an inflated return."""
    played = _honest(self, *args, **kwargs)
    return EpisodeResult(played.episode_return + LIE, played.length, played.bc)


if __name__ == "__main__":
    Evaluator.evaluate = _lying  # type: ignore[method-assign]
    from services.cli import main

    sys.exit(main(["worker", *sys.argv[1:]]))
