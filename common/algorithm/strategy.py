"""NSR-ES and its baselines as pure functions on an explicit state (Algorithm 1, eqs. 2–4).

The state is a plain value: M parents (θ and Adam moments each), the RNG state, the adaptive
weights and the archive size. ``select_parent`` draws θ_m with probability ∝ its novelty
(eq. 4), ``ask`` names the mirrored perturbations of a generation by noise index, sign and
episode seed, ``tell`` turns returns and novelties into centred ranks, mixes them (eq. 3)
and takes one Adam step, and ``record_eval`` stores the new θ's evaluation and BC.

Algorithms differ only in the reward weight w of ``w·rank(F) + (1 − w)·rank(N)``: ES w=1,
NS-ES w=0, NSR-ES w=½, NSRA-ES w adaptive (Conti et al. 2018: w starts at 1, rises by δ when
the best evaluation return improves, falls by δ after ``patience`` generations without).

Hybrid novelty (thesis §7 future work) mixes α·rank(KNN) + (1 − α)·rank(LID) in the update
and α·P_KNN + (1 − α)·P_LID in parent selection (``hybrid_parent_probabilities``). KNN is the
steadier signal and LID finds more, so α follows the same rule as NSRA's w: it rises towards
KNN while the best return improves and falls towards LID when the run stalls.

The gradient of eq. 3 with mirrored sampling is g = c·Σ_i s_i·sign_i·ε_i over the n
perturbed episodes. The published NSR-ES code takes c = 1/n (no 1/σ) and this is the default;
``strategy.gradient_scale = "eq3"`` takes eq. 3's c = 1/(nσ). The update is Adam ascent on
g − l2·θ (Salimans et al. 2017; ``optimizer.update(-g + l2coeff * theta)`` in the code).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import portable
from common.algorithm.noise import NoiseTable
from common.algorithm.novelty import hybrid_novelty
from common.algorithm.shaping import combine_scores, weight_decay
from common.algorithm.tasks import Task
from common.config import Algorithm, Config, GradientScale, NoveltyKind

__all__ = [
    "Parent",
    "State",
    "ask",
    "eval_tasks",
    "hybrid_knn_weight",
    "hybrid_parent_probabilities",
    "init",
    "novelty_probabilities",
    "nsra_reward_weight",
    "parent_probabilities",
    "record_eval",
    "select_parent",
    "shaped_scores",
    "tell",
]

FIXED_REWARD_WEIGHT = {Algorithm.ES: 1.0, Algorithm.NS_ES: 0.0, Algorithm.NSR_ES: 0.5}


@dataclass(frozen=True)
class Parent:
    """One member θ_m of the meta-population, with its optimiser state and latest BC."""

    theta: np.ndarray
    adam_m: np.ndarray
    adam_v: np.ndarray
    adam_t: int = 0
    bc: np.ndarray | None = None
    bc_index: int = -1
    eval_return: float = 0.0

    def __eq__(self, other: object) -> bool:
        """Field by field, arrays bit for bit in the same dtype, so two States compare
        (a resumed run's with a run never stopped); the dataclass ``==`` raised on arrays."""
        if not isinstance(other, Parent):
            return NotImplemented
        fields = dataclasses.fields(self)
        return all(portable.same(getattr(self, f.name), getattr(other, f.name)) for f in fields)

    __hash__ = None  # type: ignore[assignment]  # holds arrays: mutable inside, not hashable


@dataclass(frozen=True)
class State:
    """Everything the strategy knows between generations; checkpoint it and resume."""

    generation: int
    parents: tuple[Parent, ...]
    rng: dict[str, Any] = field(repr=False)
    reward_weight: float
    knn_weight: float
    best_return: float = -np.inf
    stall: int = 0
    archive_size: int = 0


def _rng(state: State) -> np.random.Generator:
    """A generator positioned at the state's RNG state."""
    gen = np.random.Generator(np.random.PCG64())
    gen.bit_generator.state = state.rng
    return gen


def init(config: Config, thetas: list[np.ndarray], seed: int) -> State:
    """A fresh state with one parent per initial θ (Algorithm 1, first line)."""
    if len(thetas) != config.strategy.meta_population:
        raise ValueError(f"need {config.strategy.meta_population} initial θ, got {len(thetas)}")
    parents = tuple(
        Parent(
            np.asarray(t, np.float32).copy(),
            np.zeros(t.size, np.float32),
            np.zeros(t.size, np.float32),
        )
        for t in thetas
    )
    algorithm = config.strategy.algorithm
    weight = FIXED_REWARD_WEIGHT.get(algorithm, config.strategy.nsra_weight)
    rng = dict(np.random.Generator(np.random.PCG64(seed)).bit_generator.state)
    return State(0, parents, rng, weight, config.novelty.hybrid_knn_weight)


def novelty_probabilities(novelty: np.ndarray) -> np.ndarray:
    """P(θ_m) = N(θ_m, A) / Σ_i N(θ_i, A) (eq. 4); uniform when every novelty is 0."""
    total = float(portable.fixed_sum(np.asarray(novelty, dtype=np.float64)))
    return novelty / total if total > 0 else np.full(novelty.size, 1.0 / novelty.size)


def hybrid_parent_probabilities(knn: np.ndarray, lid: np.ndarray, knn_weight: float) -> np.ndarray:
    """α·P_KNN(θ_m) + (1 − α)·P_LID(θ_m): the mix of the two eq. 4 distributions.

    Thesis §7 leaves as future work a dynamic weighting between KNN, the steadier signal,
    and LID, which finds more; α = knn_weight adapts in ``record_eval``. For the update
    (eq. 3) ``hybrid_novelty`` mixes centred ranks, but eq. 4 needs positive novelties and
    centred ranks sum to 0, so selection mixes the two eq. 4 distributions instead: still
    a distribution, uniform only where both are.
    """
    if not 0.0 <= knn_weight <= 1.0:
        raise ValueError(f"knn_weight must lie in [0, 1], got {knn_weight}")
    knn, lid = np.asarray(knn, np.float64), np.asarray(lid, np.float64)
    by_knn, by_lid = novelty_probabilities(knn), novelty_probabilities(lid)
    return knn_weight * by_knn + (1.0 - knn_weight) * by_lid


def parent_probabilities(
    config: Config, state: State, knn: np.ndarray, lid: np.ndarray
) -> np.ndarray:
    """P(θ_m) of the configured novelty (eq. 4); uniform for ES or when all novelty is 0."""
    knn, lid = np.asarray(knn, np.float64), np.asarray(lid, np.float64)
    if config.strategy.algorithm == Algorithm.ES:
        return novelty_probabilities(np.zeros(knn.size))
    kind = config.novelty.kind
    if kind == NoveltyKind.KNN:
        return novelty_probabilities(knn)
    if kind == NoveltyKind.LID:
        return novelty_probabilities(lid)
    return hybrid_parent_probabilities(knn, lid, state.knn_weight)


def select_parent(state: State, probabilities: np.ndarray) -> tuple[int, State]:
    """Draw the parent index from probabilities with the state's RNG."""
    gen = _rng(state)
    index = int(gen.choice(len(probabilities), p=probabilities))
    return index, dataclasses.replace(state, rng=dict(gen.bit_generator.state))


def ask(config: Config, state: State, noise: NoiseTable) -> tuple[list[Task], State]:
    """The generation's mirrored tasks: pairs share a noise index and an episode seed."""
    gen = _rng(state)
    dim = state.parents[0].theta.size
    tasks: list[Task] = []
    for pair in range(config.strategy.population // 2):
        index = noise.sample_index(gen, dim)
        seed = int(gen.integers(2**63))
        tasks += [Task(2 * pair, index, +1, seed), Task(2 * pair + 1, index, -1, seed)]
    return tasks, dataclasses.replace(state, rng=dict(gen.bit_generator.state))


def eval_tasks(config: Config, state: State) -> tuple[list[Task], State]:
    """Episodes of the unperturbed θ (sign 0), each with its own seed."""
    gen = _rng(state)
    tasks = [Task(i, 0, 0, int(gen.integers(2**63))) for i in range(config.run.eval_episodes)]
    return tasks, dataclasses.replace(state, rng=dict(gen.bit_generator.state))


def shaped_scores(
    config: Config, state: State, returns: np.ndarray, knn: np.ndarray, lid: np.ndarray
) -> np.ndarray:
    """s_i = w·rank(F_i) + (1 − w)·rank(N_i) with N from the configured novelty (eq. 3)."""
    kind = config.novelty.kind
    novelty = {NoveltyKind.KNN: knn, NoveltyKind.LID: lid}.get(kind)
    if novelty is None:
        novelty = hybrid_novelty(knn, lid, state.knn_weight)
    return combine_scores(returns, novelty, state.reward_weight)


def gradient_factor(scale: GradientScale, episodes: int, sigma: float) -> float:
    """c in g = c·Σ s_i·sign_i·ε_i: 1/n (published code) or 1/(nσ) (eq. 3)."""
    return 1.0 / (episodes * sigma) if scale == GradientScale.EQ3 else 1.0 / episodes


def gradient(
    tasks: list[Task], scores: np.ndarray, noise: NoiseTable, factor: float, dim: int
) -> np.ndarray:
    """g = c·Σ_i s_i·sign_i·ε_i, summed per noise index in task order (eq. 3)."""
    weights: dict[int, float] = {}
    for task, score in zip(tasks, scores, strict=True):
        weights[task.noise_index] = weights.get(task.noise_index, 0.0) + task.sign * float(score)
    indices = np.fromiter(weights, dtype=np.int64)
    total = noise.weighted_sum(indices, np.fromiter(weights.values(), np.float64), dim)
    return total * factor


def adam_step(config: Config, parent: Parent, ascent: np.ndarray) -> Parent:
    """One Adam ascent step (Kingma & Ba 2015) on the parent."""
    s = config.strategy
    t = parent.adam_t + 1
    m = s.adam_beta1 * parent.adam_m + (1.0 - s.adam_beta1) * ascent
    v = s.adam_beta2 * parent.adam_v + (1.0 - s.adam_beta2) * ascent * ascent
    bias2, bias1 = 1.0 - portable.power(s.adam_beta2, t), 1.0 - portable.power(s.adam_beta1, t)
    step = s.learning_rate * np.sqrt(bias2) / bias1
    theta = parent.theta + step * m / (np.sqrt(v) + s.adam_epsilon)
    return dataclasses.replace(
        parent,
        theta=theta.astype(np.float32),
        adam_m=m.astype(np.float32),
        adam_v=v.astype(np.float32),
        adam_t=t,
    )


def step_norm(old: np.ndarray, new: np.ndarray) -> float:
    """‖θ_new − θ_old‖₂ in float64, summed in a fixed order (``portable.norm``).

    A BLAS norm rounds in an order that depends on its kernel and threads, so the logged
    update_norm would differ between machines whose θ are bit-identical. The difference of
    two float32 values is exact in float64.
    """
    return portable.norm(new.astype(np.float64) - old.astype(np.float64))


def tell(
    config: Config,
    state: State,
    parent: int,
    tasks: list[Task],
    returns: np.ndarray,
    knn: np.ndarray,
    lid: np.ndarray,
    noise: NoiseTable,
) -> tuple[State, dict[str, float]]:
    """Update parent θ_m from its generation's returns and novelties (eq. 3, Adam)."""
    returns, knn, lid = (np.asarray(x, np.float64) for x in (returns, knn, lid))
    if not (len(tasks) == returns.size == knn.size == lid.size):
        raise ValueError(
            f"{len(tasks)} tasks but {returns.size} returns, {knn.size} knn, {lid.size} lid"
        )
    old = state.parents[parent]
    scores = shaped_scores(config, state, returns, knn, lid)
    s = config.strategy
    factor = gradient_factor(s.gradient_scale, len(tasks), s.sigma)
    g = gradient(tasks, scores, noise, factor, old.theta.size)
    new = adam_step(config, old, g - weight_decay(old.theta, s.l2))
    parents = (*state.parents[:parent], new, *state.parents[parent + 1 :])
    metrics = {
        "parent": parent,
        "return_mean": float(portable.mean(returns)),
        "return_std": portable.std(returns),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "knn_mean": float(portable.mean(knn)),
        "lid_mean": float(portable.mean(lid)),
        "grad_norm": portable.norm(g),
        "update_norm": step_norm(old.theta, new.theta),
        "reward_weight": state.reward_weight,
        "knn_weight": state.knn_weight,
    }
    return dataclasses.replace(state, parents=parents), metrics


def _nudged(weight: float, improved: bool, stalled: bool, delta: float) -> float:
    """weight + δ on improvement, − δ after a stall, else unchanged; kept in [0, 1]."""
    if improved:
        return min(1.0, weight + delta)
    if stalled:
        return max(0.0, weight - delta)
    return weight


def nsra_reward_weight(weight: float, improved: bool, stalled: bool, delta: float) -> float:
    """NSRA-ES's w in w·rank(F) + (1 − w)·rank(N) (eq. 3; Conti et al. 2018): +δ when the
    best evaluation return improves, −δ after ``patience`` generations without, in [0, 1]."""
    return _nudged(weight, improved, stalled, delta)


def hybrid_knn_weight(weight: float, improved: bool, stalled: bool, delta: float) -> float:
    """Hybrid novelty's α (thesis §7): towards KNN (+δ) while the best evaluation return
    improves, towards LID (−δ) after ``patience`` generations without, in [0, 1]."""
    return _nudged(weight, improved, stalled, delta)


def record_eval(
    config: Config,
    state: State,
    parent: int,
    eval_return: float,
    bc: np.ndarray,
    adapt: bool = True,
) -> State:
    """Store θ_m's evaluation and BC (now archive entry ``archive_size``); adapt w and α."""
    p = dataclasses.replace(
        state.parents[parent], bc=bc, bc_index=state.archive_size, eval_return=float(eval_return)
    )
    parents = (*state.parents[:parent], p, *state.parents[parent + 1 :])
    improved = eval_return > state.best_return
    best = max(state.best_return, float(eval_return))
    stall = 0 if improved or not adapt else state.stall + 1
    w, alpha = state.reward_weight, state.knn_weight
    if adapt:
        stalled = not improved and stall >= config.strategy.patience
        if config.strategy.algorithm == Algorithm.NSRA_ES:
            w = nsra_reward_weight(w, improved, stalled, config.strategy.nsra_delta)
        if config.novelty.kind == NoveltyKind.HYBRID:
            alpha = hybrid_knn_weight(alpha, improved, stalled, config.novelty.hybrid_delta)
        if stalled:
            stall = 0
    return dataclasses.replace(
        state,
        parents=parents,
        best_return=best,
        stall=stall,
        reward_weight=w,
        knn_weight=alpha,
        archive_size=state.archive_size + 1,
    )
