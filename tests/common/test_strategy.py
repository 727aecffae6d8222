"""The strategy as pure functions: init/ask/tell, the mirrored gradient (eq. 3), Adam, eq. 4
parent selection, and the adaptive weights of NSRA-ES and hybrid novelty. No env, no bus."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.algorithm import strategy
from common.algorithm.noise import NoiseTable
from common.algorithm.novelty import hybrid_novelty
from common.algorithm.tasks import Task
from common.config import Config, GradientScale, load_config


def config(**overrides) -> Config:
    return load_config(None, {"strategy.noise_table_size": 10_000, **overrides})


def fresh_state(cfg: Config, dim: int = 3, seed: int = 0) -> strategy.State:
    thetas = [np.full(dim, float(m), np.float32) for m in range(cfg.strategy.meta_population)]
    return strategy.init(cfg, thetas, seed)


# --- the mirrored ES gradient --------------------------------------------------------------


def test_gradient_hand_computed_on_a_tiny_table() -> None:
    noise = NoiseTable(5, 6)
    eps0, eps2 = noise.table[0:3].astype(float), noise.table[2:5].astype(float)
    tasks = [Task(0, 0, +1, 11), Task(1, 0, -1, 11), Task(2, 2, +1, 12), Task(3, 2, -1, 12)]
    scores = np.array([0.5, -0.5, 0.25, 0.25])
    # published: g = 1/n Σ s_i·sign_i·ε_i = ((0.5 + 0.5)·ε0 + (0.25 − 0.25)·ε2) / 4 = ε0 / 4
    factor = strategy.gradient_factor(GradientScale.PUBLISHED, len(tasks), 0.5)
    assert factor == 0.25
    got = strategy.gradient(tasks, scores, noise, factor, 3)
    np.testing.assert_allclose(got, eps0 / 4, rtol=1e-12)
    # eq. 3: 1/(nσ) with σ = 0.5 doubles it
    assert strategy.gradient_factor(GradientScale.EQ3, len(tasks), 0.5) == 0.5
    # Swap the pair's scores: the ε0 term flips sign and the ε2 term appears.
    scores = np.array([-0.5, 0.5, 0.5, -0.5])
    expected = (-1.0 * eps0 + 1.0 * eps2) / 4
    np.testing.assert_allclose(
        strategy.gradient(tasks, scores, noise, factor, 3), expected, rtol=1e-12
    )


def test_gradient_matches_an_explicit_sum_on_random_tasks() -> None:
    noise = NoiseTable(9, 5000)
    rng = np.random.default_rng(0)
    dim, sigma = 50, 0.03
    tasks = []
    for pair in range(10):
        index = int(rng.integers(0, 5000 - dim))
        tasks += [Task(2 * pair, index, +1, pair), Task(2 * pair + 1, index, -1, pair)]
    scores = rng.uniform(-0.5, 0.5, len(tasks))
    expected = np.zeros(dim)
    for task, score in zip(tasks, scores, strict=True):
        expected += score * task.sign * noise.table[task.noise_index : task.noise_index + dim]
    expected /= len(tasks) * sigma
    factor = strategy.gradient_factor(GradientScale.EQ3, len(tasks), sigma)
    np.testing.assert_allclose(
        strategy.gradient(tasks, scores, noise, factor, dim), expected, rtol=1e-10, atol=1e-12
    )


# --- Adam ----------------------------------------------------------------------------------


def textbook_adam(theta, grads, lr, b1, b2, eps):
    """Kingma & Ba (2015), Algorithm 1, as ascent; returns θ after each step."""
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    out = []
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1**t)
        v_hat = v / (1 - b2**t)
        theta = theta + lr * m_hat / (np.sqrt(v_hat) + eps)
        out.append(theta)
    return out


def test_adam_first_step_by_hand() -> None:
    cfg = config(**{"strategy.learning_rate": 0.1})
    parent = strategy.Parent(
        np.array([1.0, -2.0], np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32)
    )
    new = strategy.adam_step(cfg, parent, np.array([0.5, -1.0]))
    # t = 1: m̂ = g, v̂ = g², so the step is lr·g/|g| = ±0.1 (ε = 1e-8 is negligible).
    np.testing.assert_allclose(new.theta, [1.1, -2.1], rtol=1e-6)
    # m = (1 − β1)·g, v = (1 − β2)·g²
    np.testing.assert_allclose(new.adam_m, [0.05, -0.1], rtol=1e-6)
    np.testing.assert_allclose(new.adam_v, [0.00025, 0.001], rtol=1e-6)
    assert new.adam_t == 1
    assert new.theta.dtype == np.float32


def test_adam_matches_textbook_adam_over_several_steps() -> None:
    cfg = config(
        **{"strategy.learning_rate": 0.01, "strategy.adam_beta1": 0.8, "strategy.adam_beta2": 0.99}
    )
    rng = np.random.default_rng(2)
    theta0 = rng.standard_normal(20)
    grads = [rng.standard_normal(20) for _ in range(6)]
    expected = textbook_adam(theta0, grads, 0.01, 0.8, 0.99, 1e-8)
    parent = strategy.Parent(
        theta0.astype(np.float32), np.zeros(20, np.float32), np.zeros(20, np.float32)
    )
    for step, g in enumerate(grads):
        parent = strategy.adam_step(cfg, parent, g)
        np.testing.assert_allclose(parent.theta, expected[step], rtol=1e-5, atol=1e-6)
    assert parent.adam_t == 6


# --- ES on a synthetic problem -------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_es_climbs_a_1000_dimensional_quadratic(seed: int) -> None:
    dim, sigma = 1000, 0.1
    cfg = config(
        **{
            "strategy.algorithm": "es",
            "strategy.population": 100,
            "strategy.meta_population": 1,
            "strategy.learning_rate": 0.05,
            "strategy.sigma": sigma,
            "strategy.l2": 0.0,
            "strategy.noise_table_size": 200_000,
        }
    )
    noise = NoiseTable(cfg.strategy.noise_seed + seed, cfg.strategy.noise_table_size)
    target = np.random.default_rng(100 + seed).standard_normal(dim)
    state = strategy.init(cfg, [np.zeros(dim, np.float32)], seed)
    start = np.linalg.norm(state.parents[0].theta - target)
    zeros = np.zeros(cfg.strategy.population)
    for _ in range(100):
        tasks, state = strategy.ask(cfg, state, noise)
        theta = state.parents[0].theta.astype(np.float64)
        fitness = np.array(
            [
                -np.sum((theta + t.sign * sigma * noise.get(t.noise_index, dim) - target) ** 2)
                for t in tasks
            ]
        )
        state, metrics = strategy.tell(cfg, state, 0, tasks, fitness, zeros, zeros, noise)
        assert math.isfinite(metrics["grad_norm"])
    end = np.linalg.norm(state.parents[0].theta - target)
    assert end < 0.5 * start


# --- eq. 4: parent selection ---------------------------------------------------------------

KNN = np.array([1.0, 3.0, 0.0, 4.0])
LID = np.array([2.0, 2.0, 4.0, 0.0])


@pytest.mark.parametrize(
    ("algorithm", "kind", "expected"),
    [
        ("es", "knn", [0.25, 0.25, 0.25, 0.25]),
        ("es", "lid", [0.25, 0.25, 0.25, 0.25]),
        ("nsr-es", "knn", [1 / 8, 3 / 8, 0.0, 4 / 8]),
        ("ns-es", "knn", [1 / 8, 3 / 8, 0.0, 4 / 8]),
        ("nsra-es", "lid", [2 / 8, 2 / 8, 4 / 8, 0.0]),
        # hybrid with knn_weight 0.3: 0.3·KNN/ΣKNN + 0.7·LID/ΣLID
        ("nsr-es", "hybrid", [0.3 / 8 + 1.4 / 8, 0.9 / 8 + 1.4 / 8, 2.8 / 8, 1.2 / 8]),
    ],
)
def test_parent_probabilities_follow_eq_4(algorithm: str, kind: str, expected: list) -> None:
    cfg = config(
        **{
            "strategy.algorithm": algorithm,
            "novelty.kind": kind,
            "novelty.hybrid_knn_weight": 0.3,
            "strategy.meta_population": 4,
        }
    )
    probs = strategy.parent_probabilities(cfg, fresh_state(cfg), KNN, LID)
    np.testing.assert_allclose(probs, expected, atol=1e-15)
    assert probs.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("kind", ["knn", "lid", "hybrid"])
def test_all_zero_novelty_gives_uniform_parents(kind: str) -> None:
    cfg = config(
        **{"strategy.algorithm": "nsr-es", "novelty.kind": kind, "strategy.meta_population": 3}
    )
    probs = strategy.parent_probabilities(cfg, fresh_state(cfg), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(probs, [1 / 3] * 3)


def test_hybrid_with_one_zero_novelty_kind_stays_a_distribution() -> None:
    cfg = config(
        **{
            "novelty.kind": "hybrid",
            "novelty.hybrid_knn_weight": 0.5,
            "strategy.meta_population": 2,
        }
    )
    probs = strategy.parent_probabilities(cfg, fresh_state(cfg), np.array([1.0, 3.0]), np.zeros(2))
    # 0.5·[¼, ¾] + 0.5·uniform
    np.testing.assert_allclose(probs, [0.375, 0.625])


def test_novelty_probabilities_normalise_and_fall_back_to_uniform() -> None:
    np.testing.assert_array_equal(
        strategy.novelty_probabilities(np.array([1.0, 3.0, 0.0, 4.0])), [1 / 8, 3 / 8, 0.0, 4 / 8]
    )
    np.testing.assert_array_equal(strategy.novelty_probabilities(np.zeros(4)), [0.25] * 4)
    np.testing.assert_array_equal(strategy.novelty_probabilities(np.array([5.0])), [1.0])


@pytest.mark.parametrize(
    ("weight", "expected"),
    [
        (1.0, [1 / 8, 3 / 8, 0.0, 4 / 8]),  # KNN's eq. 4 alone
        (0.0, [2 / 8, 2 / 8, 4 / 8, 0.0]),  # LID's eq. 4 alone
        (0.25, [0.25 / 8 + 1.5 / 8, 0.75 / 8 + 1.5 / 8, 3 / 8, 1 / 8]),
    ],
)
def test_hybrid_parent_probabilities_mix_the_two_eq_4_distributions(
    weight: float, expected: list[float]
) -> None:
    probs = strategy.hybrid_parent_probabilities(KNN, LID, weight)
    np.testing.assert_allclose(probs, expected, atol=1e-15)
    assert probs.sum() == pytest.approx(1.0) and (probs >= 0).all()
    # not the centred-rank mix of the update (eq. 3), which sums to 0 and goes negative
    assert not np.allclose(probs, hybrid_novelty(KNN, LID, weight))


def test_hybrid_parent_probabilities_exact_and_degenerate() -> None:
    # bit for bit the mix parent selection used before it had a name
    got = strategy.hybrid_parent_probabilities(KNN, LID, 0.3)
    assert got.tobytes() == (0.3 * (KNN / KNN.sum()) + 0.7 * (LID / LID.sum())).tobytes()
    np.testing.assert_array_equal(
        strategy.hybrid_parent_probabilities(np.zeros(3), np.zeros(3), 0.6), [1 / 3] * 3
    )
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="knn_weight"):
            strategy.hybrid_parent_probabilities(KNN, LID, bad)


@pytest.mark.parametrize("update", [strategy.nsra_reward_weight, strategy.hybrid_knn_weight])
def test_weight_updates_step_by_delta_within_the_unit_interval(update) -> None:
    assert update(0.5, True, False, 0.1) == 0.5 + 0.1
    assert update(0.5, False, True, 0.1) == 0.5 - 0.1
    assert update(0.5, False, False, 0.1) == 0.5  # neither improved nor stalled yet
    assert update(0.95, True, False, 0.1) == 1.0
    assert update(0.05, False, True, 0.1) == 0.0
    assert update(0.0, False, True, 0.1) == 0.0 and update(1.0, True, False, 0.1) == 1.0
    assert update(0.3, True, True, 0.1) == 0.3 + 0.1  # an improvement is never a stall
    assert update(0.3, True, False, 0.0) == 0.3


@pytest.mark.parametrize("probs", [[0.1, 0.2, 0.7], [0.5, 0.0, 0.5], [1.0, 0.0, 0.0]])
def test_select_parent_frequencies_follow_the_probabilities(probs: list[float]) -> None:
    cfg = config(**{"strategy.meta_population": 3})
    state = fresh_state(cfg, seed=12345)
    p = np.array(probs)
    n = 20_000
    counts = np.zeros(3)
    for _ in range(n):
        index, state = strategy.select_parent(state, p)
        counts[index] += 1
    freq = counts / n
    bound = 5 * np.sqrt(p * (1 - p) / n) + 1e-12  # five standard errors
    assert (np.abs(freq - p) <= bound).all(), (freq, p)
    assert counts[p == 0].sum() == 0


def test_select_parent_is_a_function_of_the_state() -> None:
    cfg = config(**{"strategy.meta_population": 3})
    state = fresh_state(cfg, seed=3)
    p = np.array([1 / 3] * 3)
    first = [strategy.select_parent(state, p)[0] for _ in range(5)]
    assert len(set(first)) == 1  # same state, same draw
    draws, s = [], state
    for _ in range(30):
        index, s = strategy.select_parent(s, p)
        draws.append(index)
    assert len(set(draws)) == 3  # the RNG advances through the returned state
    assert state.rng == fresh_state(cfg, seed=3).rng  # the input state is not mutated


# --- ask / eval_tasks / init / tell --------------------------------------------------------


def test_ask_gives_mirrored_pairs_named_by_index_and_seed() -> None:
    cfg = config(**{"strategy.population": 10, "strategy.meta_population": 1})
    noise = NoiseTable(1, 10_000)
    state = fresh_state(cfg, dim=50)
    tasks, new_state = strategy.ask(cfg, state, noise)
    assert [t.task_id for t in tasks] == list(range(10))
    for plus, minus in zip(tasks[0::2], tasks[1::2], strict=True):
        assert (plus.sign, minus.sign) == (1, -1)
        assert plus.noise_index == minus.noise_index
        assert plus.episode_seed == minus.episode_seed
        assert 0 <= plus.noise_index <= 10_000 - 50
    assert len({t.noise_index for t in tasks}) == 5
    assert strategy.ask(cfg, state, noise)[0] == tasks  # deterministic in the state
    assert strategy.ask(cfg, new_state, noise)[0] != tasks  # and the state advanced


def test_eval_tasks_are_unperturbed_with_distinct_seeds() -> None:
    cfg = config(**{"run.eval_episodes": 4})
    tasks, _ = strategy.eval_tasks(cfg, fresh_state(cfg))
    assert [t.sign for t in tasks] == [0, 0, 0, 0]
    assert len({t.episode_seed for t in tasks}) == 4


@pytest.mark.parametrize(
    ("algorithm", "weight"), [("es", 1.0), ("ns-es", 0.0), ("nsr-es", 0.5), ("nsra-es", 0.8)]
)
def test_init_sets_the_reward_weight(algorithm: str, weight: float) -> None:
    cfg = config(
        **{
            "strategy.algorithm": algorithm,
            "strategy.nsra_weight": 0.8,
            "novelty.hybrid_knn_weight": 0.3,
            "strategy.meta_population": 2,
        }
    )
    state = fresh_state(cfg)
    assert state.reward_weight == weight
    assert state.knn_weight == 0.3
    assert state.generation == 0 and state.archive_size == 0 and state.best_return == -np.inf
    assert len(state.parents) == 2
    np.testing.assert_array_equal(state.parents[1].theta, np.ones(3, np.float32))
    assert not state.parents[1].adam_m.any() and not state.parents[1].adam_v.any()


def test_init_needs_one_theta_per_parent() -> None:
    cfg = config(**{"strategy.meta_population": 3})
    with pytest.raises(ValueError, match="need 3"):
        strategy.init(cfg, [np.zeros(3, np.float32)], 0)


def test_init_copies_theta() -> None:
    cfg = config(**{"strategy.meta_population": 1})
    theta = np.zeros(3, np.float32)
    state = strategy.init(cfg, [theta], 0)
    theta[0] = 99.0
    assert state.parents[0].theta[0] == 0.0


def test_step_norm_is_exact_for_a_published_size_step() -> None:
    # Adam's first step on the published Frostbite net: ±lr on each of ~1e6 float32 entries.
    rng = np.random.default_rng(0)
    old = rng.standard_normal(1_009_058).astype(np.float32) * np.float32(0.05)
    new = old + np.where(rng.random(old.size) < 0.5, 0.01, -0.01).astype(np.float32)
    exact = math.sqrt(math.fsum(float(d) ** 2 for d in new.astype(np.float64) - old))
    assert strategy.step_norm(old, new) == pytest.approx(exact, rel=1e-12)


def test_tell_updates_only_the_chosen_parent() -> None:
    cfg = config(**{"strategy.population": 6, "strategy.meta_population": 3, "strategy.sigma": 0.1})
    noise = NoiseTable(1, 10_000)
    state = fresh_state(cfg, dim=20)
    tasks, state = strategy.ask(cfg, state, noise)
    returns = np.array([1.0, 2.0, 5.0, 0.0, 3.0, 3.0])
    knn, lid = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), np.array([1.0, 1.0, 2.0, 1.0, 0.0, 1.0])
    new, metrics = strategy.tell(cfg, state, 1, tasks, returns, knn, lid, noise)
    assert new.parents[0] is state.parents[0] and new.parents[2] is state.parents[2]
    assert new.parents[1].adam_t == 1
    assert not np.array_equal(new.parents[1].theta, state.parents[1].theta)
    assert metrics["parent"] == 1
    assert metrics["return_mean"] == pytest.approx(returns.mean())
    assert metrics["return_max"] == 5.0 and metrics["return_min"] == 0.0
    assert metrics["knn_mean"] == pytest.approx(knn.mean())
    assert metrics["lid_mean"] == pytest.approx(lid.mean())
    step = new.parents[1].theta.astype(np.float64) - state.parents[1].theta
    assert metrics["update_norm"] == pytest.approx(math.sqrt(math.fsum(step * step)), rel=1e-12)
    # The step follows the shaped-score gradient minus weight decay, through Adam's first step.
    scores = strategy.shaped_scores(cfg, state, returns, knn, lid)
    raw = strategy.gradient(tasks, scores, noise, 1.0 / len(tasks), 20)  # published: 1/n
    g = raw - cfg.strategy.l2 * state.parents[1].theta
    expected = strategy.adam_step(cfg, state.parents[1], g).theta
    np.testing.assert_array_equal(new.parents[1].theta, expected)
    assert metrics["grad_norm"] == pytest.approx(float(np.linalg.norm(raw)))


def test_tell_rejects_mismatched_lengths() -> None:
    cfg = config(**{"strategy.population": 4, "strategy.meta_population": 1})
    noise = NoiseTable(1, 10_000)
    state = fresh_state(cfg)
    tasks, state = strategy.ask(cfg, state, noise)
    with pytest.raises(ValueError, match="4 tasks"):
        strategy.tell(cfg, state, 0, tasks, np.zeros(3), np.zeros(4), np.zeros(4), noise)


# --- shaped scores (eq. 3) -----------------------------------------------------------------

RETURNS = np.array([5.0, 1.0, 3.0, 3.0])
KNN4 = np.array([0.2, 0.9, 0.4, 0.1])
LID4 = np.array([3.0, 1.0, 2.0, 4.0])
RANK_R = np.array([3, 0, 1.5, 1.5]) / 3 - 0.5
RANK_K = np.array([1, 3, 2, 0]) / 3 - 0.5
RANK_L = np.array([2, 0, 1, 3]) / 3 - 0.5


@pytest.mark.parametrize(
    ("algorithm", "kind", "expected"),
    [
        ("es", "lid", RANK_R),
        ("ns-es", "knn", RANK_K),
        ("ns-es", "lid", RANK_L),
        ("nsr-es", "knn", (RANK_R + RANK_K) / 2),
        ("nsr-es", "lid", (RANK_R + RANK_L) / 2),
        # hybrid: the novelty is the knn_weight mix of ranks (0.25 here), then ranked again
        ("ns-es", "hybrid", None),
    ],
)
def test_shaped_scores(algorithm: str, kind: str, expected) -> None:
    cfg = config(
        **{
            "strategy.algorithm": algorithm,
            "novelty.kind": kind,
            "novelty.hybrid_knn_weight": 0.25,
            "strategy.meta_population": 1,
        }
    )
    got = strategy.shaped_scores(cfg, fresh_state(cfg), RETURNS, KNN4, LID4)
    if expected is None:
        mix = 0.25 * RANK_K + 0.75 * RANK_L  # [0.083, −0.125, 0, 0.167] → ranks [2, 0, 1, 3]
        expected = np.array([2, 0, 1, 3]) / 3 - 0.5
        assert np.argsort(mix).tolist() == [1, 2, 0, 3]
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_nsr_es_with_tied_returns_is_half_of_ns_es() -> None:
    # Sparse reward: every episode scores the same, rank(F) = 0, so NSR-ES = ½ NS-ES.
    tied = np.full(4, -200.0)
    scores = {}
    for algorithm in ("es", "ns-es", "nsr-es"):
        cfg = config(**{"strategy.algorithm": algorithm, "strategy.meta_population": 1})
        scores[algorithm] = strategy.shaped_scores(cfg, fresh_state(cfg), tied, KNN4, LID4)
    np.testing.assert_allclose(scores["ns-es"], RANK_L, atol=1e-15)
    np.testing.assert_allclose(scores["nsr-es"], RANK_L / 2, atol=1e-15)
    np.testing.assert_array_equal(scores["es"], np.zeros(4))


# --- NSRA-ES and hybrid adaptation ---------------------------------------------------------


def adapt_run(cfg: Config, returns: list[float]) -> list[tuple[float, float, int]]:
    """(reward weight, knn weight, stall) after each record_eval of the given eval returns."""
    state = strategy.init(cfg, [np.zeros(2, np.float32)], 0)
    out = []
    for r in returns:
        state = strategy.record_eval(cfg, state, 0, r, np.zeros(2, np.float32))
        out.append((state.reward_weight, state.knn_weight, state.stall))
    return out


# improve ×3, stall ×3 (the third triggers a step down), stall ×3 (another), improve once
RETURNS_SEQ = [1.0, 2.0, 3.0, 3.0, 2.0, 1.0, 0.0, 0.0, 0.0, 10.0]
STEPS = [+1, +1, +1, 0, 0, -1, 0, 0, -1, +1]
STALLS = [0, 0, 0, 1, 2, 0, 1, 2, 0, 0]


def test_nsra_weight_rises_on_improvement_and_falls_after_patience() -> None:
    cfg = config(
        **{
            "strategy.algorithm": "nsra-es",
            "strategy.nsra_weight": 0.5,
            "strategy.nsra_delta": 0.1,
            "strategy.patience": 3,
            "strategy.meta_population": 1,
        }
    )
    got = adapt_run(cfg, RETURNS_SEQ)
    expected_w = 0.5 + 0.1 * np.cumsum(STEPS)
    np.testing.assert_allclose([g[0] for g in got], expected_w, atol=1e-12)
    assert [g[2] for g in got] == STALLS
    assert all(g[1] == 0.5 for g in got)  # knn weight untouched: novelty is not hybrid


def test_hybrid_knn_weight_rises_on_improvement_and_falls_after_patience() -> None:
    cfg = config(
        **{
            "strategy.algorithm": "nsr-es",
            "novelty.kind": "hybrid",
            "novelty.hybrid_knn_weight": 0.5,
            "novelty.hybrid_delta": 0.1,
            "strategy.patience": 3,
            "strategy.meta_population": 1,
        }
    )
    got = adapt_run(cfg, RETURNS_SEQ)
    np.testing.assert_allclose([g[1] for g in got], 0.5 + 0.1 * np.cumsum(STEPS), atol=1e-12)
    assert all(g[0] == 0.5 for g in got)  # NSR-ES keeps w = ½


def test_adaptive_weights_stay_in_the_unit_interval() -> None:
    cfg = config(
        **{
            "strategy.algorithm": "nsra-es",
            "novelty.kind": "hybrid",
            "strategy.nsra_weight": 0.95,
            "strategy.nsra_delta": 0.1,
            "novelty.hybrid_knn_weight": 0.05,
            "novelty.hybrid_delta": 0.1,
            "strategy.patience": 1,
            "strategy.meta_population": 1,
        }
    )
    up = adapt_run(cfg, [1.0, 2.0, 3.0])
    assert [g[0] for g in up] == [1.0, 1.0, 1.0]
    down = adapt_run(cfg, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert down[-1][0] == pytest.approx(0.0) and down[-1][1] == pytest.approx(0.0)
    assert all(0.0 <= g[0] <= 1.0 and 0.0 <= g[1] <= 1.0 for g in up + down)


@pytest.mark.parametrize("algorithm", ["es", "ns-es", "nsr-es"])
def test_fixed_algorithms_keep_their_weight(algorithm: str) -> None:
    cfg = config(
        **{"strategy.algorithm": algorithm, "strategy.patience": 1, "strategy.meta_population": 1}
    )
    weights = {g[0] for g in adapt_run(cfg, RETURNS_SEQ)}
    assert weights == {strategy.FIXED_REWARD_WEIGHT[cfg.strategy.algorithm]}


def test_record_eval_stores_the_bc_and_grows_the_archive_count() -> None:
    cfg = config(
        **{"strategy.meta_population": 2, "strategy.algorithm": "nsra-es", "strategy.patience": 1}
    )
    state = fresh_state(cfg)
    bc = np.arange(4, dtype=np.float32)
    state = strategy.record_eval(cfg, state, 1, 7.5, bc, adapt=False)
    assert state.archive_size == 1 and state.parents[1].bc_index == 0
    np.testing.assert_array_equal(state.parents[1].bc, bc)
    assert state.parents[1].eval_return == 7.5 and state.best_return == 7.5
    assert state.parents[0].bc is None
    # adapt=False (initial evaluation) never moves the weights, even on "stalls"
    before = state.reward_weight
    state = strategy.record_eval(cfg, state, 0, 1.0, bc, adapt=False)
    assert state.reward_weight == before and state.stall == 0 and state.archive_size == 2
    assert state.parents[0].bc_index == 1
    assert state.best_return == 7.5  # a worse return does not lower the best


# --- the update's scale against the published code ----------------------------------------


def l2_share(scale: str) -> float:
    """|l2·θ| / |g| for Frostbite's published-init θ and one fixed generation of 200 scores."""
    cfg = load_config(
        "frostbite-lid",
        {
            "strategy.population": 200,
            "strategy.gradient_scale": scale,
            "strategy.noise_table_size": 2_000_000,
            "policy.ref_batch_size": 2,
        },
    )
    from common.episodes.policy import AtariNet, Policy
    from common.episodes.setup import initial_thetas

    policy = Policy(AtariNet(18), True, np.zeros((2, 4, 84, 84), np.uint8))
    theta = initial_thetas(cfg, policy)[0]
    noise = NoiseTable(cfg.strategy.noise_seed, cfg.strategy.noise_table_size)
    state = strategy.init(cfg, [theta] * 3, 0)
    tasks, _ = strategy.ask(cfg, state, noise)
    scores = np.random.default_rng(0).permutation(np.linspace(-0.5, 0.5, len(tasks)))
    s = cfg.strategy
    factor = strategy.gradient_factor(s.gradient_scale, len(tasks), s.sigma)
    g = strategy.gradient(tasks, scores, noise, factor, theta.size)
    return float(np.linalg.norm(s.l2 * theta) / np.linalg.norm(g))


def test_the_l2_term_weighs_what_it_weighs_in_the_published_code() -> None:
    """With the published 1/n, l2·θ is 0.7 % of g here (1.6 % at 1,000 episodes); eq. 3's
    1/(nσ) makes it σ times that (50× weaker at σ = 0.02), which is why 1/n is the default."""
    published, eq3 = l2_share("published"), l2_share("eq3")
    # Independent estimate. |g| ≈ sqrt(dim · pairs · Var(s⁺ − s⁻)) / n, Var = 2/12 for uniform
    # ranks: sqrt(1,009,058 · 100 / 6) / 200 = 20.5. |θ|² from the Glorot init, Var = 2/(in +
    # out) per weight: fc 480 + conv1 6.4 + conv2 21.3 + out 33.6, plus 304 VBN γ = 1, so
    # |θ| = 29.1 and 0.005 · 29.1 / 20.5 = 0.0071.
    assert published == pytest.approx(0.0071, rel=0.05)
    assert eq3 == pytest.approx(0.02 * published, rel=1e-6)
