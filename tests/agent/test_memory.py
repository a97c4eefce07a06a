"""Graph memory: localisation cases, edges, overflow, forgetting, restore, vmap, and a
model-based hypothesis check against a plain-Python reference map builder."""

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from memonav_jax.agent import memory as mm

DIM = 8
CAP = 6
CFG = mm.MemoryConfig(capacity=CAP)
SMALL = mm.MemoryConfig(capacity=5)
FOUR = mm.MemoryConfig(capacity=4)

localize = jax.jit(mm.localize, static_argnames="cfg")
step = jax.jit(mm.step_memory, static_argnames="cfg")
start = jax.jit(mm.start_episode)
forget = jax.jit(mm.forget_lowest)
batched_step = jax.jit(jax.vmap(mm.step_memory, in_axes=(0, 0, 0, 0, 0, None)), static_argnums=5)
batched_forget = jax.jit(jax.vmap(mm.forget_lowest, in_axes=(0, 0, None)))


def basis(i, dim=DIM):
    return np.eye(dim, dtype=np.float32)[i]


def mix(i, j, cos_to_i):
    """Unit vector with cosine `cos_to_i` to basis i, the rest along basis j."""
    return cos_to_i * basis(i) + np.sqrt(1 - cos_to_i**2) * basis(j)


def memory_with(embeddings, cfg=CFG):
    """Nodes 0..n-1 = basis-like embeddings added in order (each new), current = last."""
    mem = start(mm.empty_memory(cfg.capacity, DIM), embeddings[0], 0)
    for t, e in enumerate(embeddings[1:], start=1):
        mem, loc = localize(mem, e, t, cfg=cfg)
        assert int(loc.kind) == mm.KIND_NEW
    return mem


def check_invariants(mem):
    valid, adj, forgotten = map(np.asarray, (mem.valid, mem.adjacency, mem.forgotten))
    assert (adj == adj.T).all(), "adjacency not symmetric"
    assert not np.diag(adj).any(), "self loop"
    assert not adj[~valid].any() and not adj[:, ~valid].any(), "edge on an invalid slot"
    assert not (forgotten & ~valid).any(), "forgotten slot is not valid"
    assert valid[int(mem.current)], "current node is not valid"
    assert valid.sum() <= valid.shape[0]
    assert np.allclose(np.linalg.norm(np.asarray(mem.features)[valid], axis=1), 1, atol=1e-5)


# ---- construction -------------------------------------------------------------------------


def test_empty_and_start_episode():
    mem = mm.empty_memory(CAP, DIM)
    assert mem.features.shape == (CAP, DIM) and mem.adjacency.shape == (CAP, CAP)
    assert int(mm.num_nodes(mem)) == 0
    mem = start(mem, 3 * basis(2), 7)
    assert np.asarray(mem.valid).tolist() == [True] + [False] * (CAP - 1)
    np.testing.assert_allclose(mem.features[0], basis(2))  # stored normalised
    assert int(mem.last_visit[0]) == 7 and int(mem.current) == 0
    assert not mem.adjacency.any() and not mem.forgotten.any()


def test_start_episode_clears_a_used_map():
    mem = memory_with([basis(i) for i in range(4)])
    mem = forget(mem, jnp.zeros(CAP), 0.5)
    assert int(mm.num_forgotten(mem)) == 2
    mem = start(mem, basis(5), 10)
    assert int(mm.num_nodes(mem)) == 1 and not mem.adjacency.any() and not mem.forgotten.any()
    assert not np.asarray(mem.features)[1:].any()


# ---- the three localisation cases ---------------------------------------------------------


def test_stay_refreshes_time_only():
    mem = memory_with([basis(0), basis(1)])
    new, loc = localize(mem, mix(1, 2, 0.9), 5, cfg=CFG)
    assert (int(loc.kind), int(loc.node), int(loc.previous)) == (mm.KIND_STAY, 1, 1)
    np.testing.assert_array_equal(new.features, mem.features)  # embedding not overwritten
    np.testing.assert_array_equal(new.adjacency, mem.adjacency)
    assert int(new.last_visit[1]) == 5 and int(new.last_visit[0]) == 0


def test_revisit_moves_to_best_match_and_overwrites():
    mem = memory_with([basis(0), basis(1), basis(2), basis(3)])  # current = 3
    e = 0.8 * basis(0) + 0.55 * basis(1) + 0.1 * basis(4)  # cos 0.82 to node 0, 0.56 to node 1
    e2 = 0.55 * basis(0) + 0.83 * basis(1)  # matches node 1 best
    new, loc = localize(mem, e, 9, cfg=CFG)
    assert (int(loc.kind), int(loc.node), int(loc.previous)) == (mm.KIND_REVISIT, 0, 3)
    np.testing.assert_allclose(new.features[0], e / np.linalg.norm(e), rtol=1e-6)
    assert bool(new.adjacency[0, 3]) and bool(new.adjacency[3, 0])
    assert int(new.last_visit[0]) == 9 and int(new.current) == 0
    new2, loc2 = localize(mem, e2, 9, cfg=CFG)
    assert int(loc2.node) == 1


def test_new_node_goes_to_first_free_slot_with_edge():
    mem = memory_with([basis(0), basis(1)])
    new, loc = localize(mem, basis(5), 3, cfg=CFG)
    assert (int(loc.kind), int(loc.node), int(loc.previous)) == (mm.KIND_NEW, 2, 1)
    assert int(mm.num_nodes(new)) == 3 and bool(new.adjacency[1, 2]) and bool(new.adjacency[2, 1])
    assert int(new.adjacency.sum()) == 4  # edges 0-1 and 1-2, both directions
    check_invariants(new)


def test_threshold_is_strict_for_stay_and_revisit():
    mem = memory_with([basis(0), basis(1)])  # cosine of an identical vector is exactly 1
    at_one = mm.MemoryConfig(capacity=CAP, threshold=1.0)
    below_one = mm.MemoryConfig(capacity=CAP, threshold=float(np.nextafter(np.float32(1), 0)))
    assert int(localize(mem, basis(1), 2, cfg=at_one)[1].kind) == mm.KIND_NEW
    assert int(localize(mem, basis(0), 2, cfg=at_one)[1].kind) == mm.KIND_NEW
    assert int(localize(mem, basis(1), 2, cfg=below_one)[1].kind) == mm.KIND_STAY
    assert int(localize(mem, basis(0), 2, cfg=below_one)[1].kind) == mm.KIND_REVISIT


def test_edges_accumulate_symmetric_without_self_loops():
    mem = memory_with([basis(0), basis(1), basis(2)])
    for t, i in enumerate([0, 0, 2, 1, 1, 0], start=3):
        mem, _ = localize(mem, basis(i), t, cfg=CFG)
        check_invariants(mem)
    expected = np.zeros((CAP, CAP), bool)
    for a, b in [(0, 1), (1, 2), (2, 0)]:
        expected[a, b] = expected[b, a] = True
    np.testing.assert_array_equal(mem.adjacency, expected)


# ---- forgetting and restoring -------------------------------------------------------------


def test_forget_lowest_drops_floor_fraction_of_valid_nodes():
    mem = memory_with([basis(i) for i in range(5)])  # N = 5, slot 5 invalid
    attention = jnp.array([0.3, 0.1, 0.5, 0.05, 0.4, -9.0])  # invalid slot lowest: ignored
    assert not forget(mem, attention, 0.0).forgotten.any()
    assert not forget(mem, attention, 0.19).forgotten.any()  # ⌊0.95⌋ = 0
    np.testing.assert_array_equal(forget(mem, attention, 0.2).forgotten, [0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(forget(mem, attention, 0.6).forgotten, [1, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(forget(mem, attention, 1.0).forgotten, [1, 1, 1, 1, 1, 0])


def test_forgetting_is_sticky_and_ties_take_lower_slots():
    mem = memory_with([basis(i) for i in range(5)])
    mem = forget(mem, jnp.array([0.3, 0.1, 0.5, 0.05, 0.4, 0.0]), 0.4)  # forgets 1, 3
    mem = forget(mem, jnp.array([0.0, 0.9, 0.9, 0.9, 0.0, 0.0]), 0.4)  # size stays 2
    np.testing.assert_array_equal(mem.forgotten, [0, 1, 0, 1, 0, 0])
    mem = forget(mem, jnp.array([0.2, 0.9, 0.2, 0.9, 0.2, 0.0]), 0.6)  # one more: tie → slot 0
    np.testing.assert_array_equal(mem.forgotten, [1, 1, 0, 1, 0, 0])


def test_forgotten_set_never_shrinks_with_a_smaller_fraction():
    mem = memory_with([basis(i) for i in range(5)])
    mem = forget(mem, jnp.array([0.3, 0.1, 0.5, 0.05, 0.4, 0.0]), 0.6)  # forgets 0, 1, 3
    mem = forget(mem, jnp.array([0.0, 0.9, 0.0, 0.9, 0.0, 0.0]), 0.2)
    np.testing.assert_array_equal(mem.forgotten, [1, 1, 0, 1, 0, 0])


def test_forget_budget_is_exact_where_float32_rounds_down():
    mem = mm.empty_memory(80, DIM).replace(valid=jnp.arange(80) < 75)
    assert np.floor(np.float32(0.84) * np.float32(75)) == 62  # the trap
    assert int(mm.num_forgotten(forget(mem, jnp.zeros(80), 0.84))) == 63  # ⌊0.84·75⌋


def test_retained_masks():
    mem = memory_with([basis(i) for i in range(4)])  # path 0-1-2-3
    mem = mem.replace(forgotten=jnp.array([0, 1, 0, 0, 0, 0], bool))
    np.testing.assert_array_equal(mm.retained(mem), [1, 0, 1, 1, 0, 0])
    adj = np.asarray(mm.retained_adjacency(mem))
    assert adj.sum() == 2 and adj[2, 3] and adj[3, 2]


def test_restore_by_revisit_not_by_stay():
    mem = memory_with([basis(0), basis(1), basis(2)])  # current = 2
    mem = mem.replace(forgotten=jnp.array([1, 0, 1, 0, 0, 0], bool))
    stayed, _ = localize(mem, basis(2), 5, cfg=CFG)
    assert bool(stayed.forgotten[2])
    revisited, loc = localize(mem, basis(0), 5, cfg=CFG)
    assert int(loc.kind) == mm.KIND_REVISIT and not bool(revisited.forgotten[0])
    assert bool(revisited.forgotten[2])


def test_step_memory_restores_on_goal_change_and_resets_on_episode_start():
    mem = memory_with([basis(0), basis(1), basis(2)])
    mem = forget(mem, jnp.arange(CAP, dtype=jnp.float32), 0.7)  # forgets 0, 1
    kept, loc = step(mem, basis(4), 5, False, False, cfg=CFG)
    assert int(loc.kind) == mm.KIND_NEW and int(mm.num_forgotten(kept)) == 2
    restored, loc = step(mem, basis(0), 5, False, True, cfg=CFG)
    assert int(loc.kind) == mm.KIND_REVISIT and not restored.forgotten.any()
    restored, _ = step(mem, basis(4), 5, False, True, cfg=CFG)
    assert not restored.forgotten.any() and int(mm.num_nodes(restored)) == 4
    reset, loc = step(mem, basis(4), 6, True, False, cfg=CFG)
    assert (int(loc.kind), int(loc.node), int(loc.previous)) == (mm.KIND_START, 0, 2)
    assert int(mm.num_nodes(reset)) == 1 and not reset.forgotten.any()
    np.testing.assert_array_equal(reset.features, start(mem, basis(4), 6).features)


# ---- overflow -----------------------------------------------------------------------------


def test_overflow_replaces_least_recent_non_current_node():
    rng = np.random.default_rng(0)
    fresh = rng.normal(size=(20, 32)).astype(np.float32)
    fresh /= np.linalg.norm(fresh, axis=1, keepdims=True)
    assert (np.abs(fresh @ fresh.T - np.eye(20)) < SMALL.threshold).all()  # never match by chance
    mem = mm.start_episode(mm.empty_memory(5, 32), fresh[0], 0)
    used, replaced = 1, 0
    for t in range(1, 21):
        revisit_slot = int(rng.integers(5))
        if rng.random() < 0.35 and bool(mem.valid[revisit_slot]):
            embedding = np.asarray(mem.features[revisit_slot])  # revisit or stay
        else:
            embedding, used = fresh[used % 20], used + 1
        before = mem
        mem, loc = localize(mem, embedding, t, cfg=SMALL)
        check_invariants(mem)
        assert int(mm.num_nodes(mem)) <= 5
        if int(loc.kind) == mm.KIND_REPLACED:
            replaced += 1
            node, prev = int(loc.node), int(before.current)
            assert bool(before.valid.all()) and node != prev
            ages = np.where(np.arange(5) == prev, np.iinfo(np.int32).max, before.last_visit)
            assert node == int(np.argmin(ages)), "replaced node is not the least recently visited"
            assert np.flatnonzero(mem.adjacency[node]).tolist() == [prev]  # old edges dropped
            np.testing.assert_allclose(mem.features[node], embedding, rtol=1e-6)
    assert replaced >= 5


def test_overflow_clears_the_replaced_nodes_forgotten_flag():
    mem = memory_with([basis(i) for i in range(5)], cfg=SMALL)  # full, current 4
    mem = mem.replace(forgotten=jnp.array([1, 0, 0, 0, 0], bool))
    mem, loc = localize(mem, basis(7), 9, cfg=SMALL)
    assert (int(loc.kind), int(loc.node)) == (mm.KIND_REPLACED, 0)
    assert not mem.forgotten.any() and int(mem.last_visit[0]) == 9


def test_current_node_is_not_replaced_even_when_times_tie():
    mem = mm.start_episode(mm.empty_memory(5, DIM), basis(0), 0)
    for i in [1, 2, 3, 4, 0]:  # all at t = 0; then back to node 0, which becomes current
        mem, _ = localize(mem, basis(i), 0, cfg=SMALL)
    mem, loc = localize(mem, basis(6), 0, cfg=SMALL)
    assert (int(loc.kind), int(loc.node), int(loc.previous)) == (mm.KIND_REPLACED, 1, 0)


# ---- validation ---------------------------------------------------------------------------


def _empty4():
    return mm.empty_memory(4, DIM)


def _batched_empty4():
    return jax.tree_util.tree_map(lambda x: x[None], _empty4())


@pytest.mark.parametrize(
    "make",
    [
        lambda: mm.MemoryConfig(capacity=1),
        lambda: mm.MemoryConfig(threshold=1.5),
        lambda: mm.MemoryConfig(forget_fraction=-0.1),
        lambda: mm.MemoryConfig(overflow="crash"),
        lambda: mm.empty_memory(4, 0),
        lambda: mm.localize(_empty4(), np.ones(DIM + 1), 0, FOUR),
        lambda: mm.localize(_empty4(), np.ones(DIM), 0),  # default capacity 100 ≠ 4
        lambda: mm.localize(_empty4(), np.ones(DIM), np.zeros(2), FOUR),
        lambda: mm.forget_lowest(_empty4(), np.ones(5), 0.2),
        lambda: mm.forget_lowest(_empty4(), np.ones(4), 1.2),
        lambda: mm.start_episode(_batched_empty4(), np.ones(DIM), 0),  # batch without vmap
        lambda: mm.step_memory(_empty4(), np.ones(DIM), 0, np.ones(2, bool), False, FOUR),
    ],
)
def test_bad_arguments_raise_value_error(make):
    with pytest.raises(ValueError):
        make()


# ---- vmap ---------------------------------------------------------------------------------


def test_jit_vmap_matches_per_env_calls():
    rng = np.random.default_rng(1)
    batch, protos = 3, np.eye(DIM, dtype=np.float32)
    mems = [mm.start_episode(mm.empty_memory(CAP, DIM), protos[b], 0) for b in range(batch)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *mems)
    for t in range(1, 9):
        noise = 0.3 * rng.normal(size=(batch, DIM)).astype(np.float32)
        emb = protos[rng.integers(4, size=batch)] + noise
        starts, goals = rng.random(batch) < 0.15, rng.random(batch) < 0.2
        ts = np.full(batch, t, np.int32)
        stacked, locs = batched_step(stacked, emb, ts, starts, goals, CFG)
        attention = rng.random((batch, CAP)).astype(np.float32)
        stacked = batched_forget(stacked, attention, 0.4)
        for b in range(batch):
            mems[b], loc = step(mems[b], emb[b], t, bool(starts[b]), bool(goals[b]), cfg=CFG)
            mems[b] = forget(mems[b], attention[b], 0.4)
            assert int(locs.kind[b]) == int(loc.kind) and int(locs.node[b]) == int(loc.node)
    for b in range(batch):
        jax.tree_util.tree_map(
            lambda x, y: np.testing.assert_array_equal(x[b], y), stacked, mems[b]
        )


# ---- model-based property test against a plain-Python reference --------------------------


class ReferenceMap:
    """Plain-Python map builder written from REFERENCE.md §3 / §7.6 and the overflow policy."""

    def __init__(self, capacity, threshold):
        self.capacity, self.threshold = capacity, threshold
        self.nodes = {}  # slot -> [unit embedding (float64), last_visit]
        self.edges, self.forgotten, self.current = set(), set(), 0

    def start(self, e, t):
        self.nodes = {0: [e / np.linalg.norm(e), t]}
        self.edges, self.forgotten, self.current = set(), set(), 0

    def localize(self, e, t):
        u = e / np.linalg.norm(e)
        sim = {i: float(f @ u) for i, (f, _) in self.nodes.items()}
        assume(all(abs(s - self.threshold) > 1e-4 for s in sim.values()))  # no float32 coin flips
        prev = self.current
        if sim[prev] > self.threshold:
            self.nodes[prev][1] = t
            return mm.KIND_STAY, prev
        matches = sorted((s, i) for i, s in sim.items() if i != prev and s > self.threshold)
        if matches:
            assume(len(matches) < 2 or matches[-1][0] - matches[-2][0] > 1e-4)
            kind, node = mm.KIND_REVISIT, matches[-1][1]
        elif len(self.nodes) < self.capacity:
            kind, node = mm.KIND_NEW, min(set(range(self.capacity)) - set(self.nodes))
        else:
            kind = mm.KIND_REPLACED
            node = min((v[1], i) for i, v in self.nodes.items() if i != prev)[1]
            self.edges = {edge for edge in self.edges if node not in edge}
        self.nodes[node] = [u, t]
        self.edges.add(frozenset((node, prev)))
        self.forgotten.discard(node)
        self.current = node
        return kind, node

    def forget(self, attention, fraction):
        budget = int(np.floor(Fraction(str(fraction)) * len(self.nodes)))
        ranked = sorted(self.nodes, key=lambda i: (i not in self.forgotten, attention[i], i))
        self.forgotten |= set(ranked[:budget])

    def assert_matches(self, mem):
        valid = np.zeros(self.capacity, bool)
        valid[list(self.nodes)] = True
        np.testing.assert_array_equal(mem.valid, valid)
        adjacency = np.zeros((self.capacity, self.capacity), bool)
        for a, b in map(tuple, self.edges):
            adjacency[a, b] = adjacency[b, a] = True
        np.testing.assert_array_equal(mem.adjacency, adjacency)
        assert sorted(np.flatnonzero(mem.forgotten)) == sorted(self.forgotten)
        assert int(mem.current) == self.current
        for i, (f, t) in self.nodes.items():
            np.testing.assert_allclose(mem.features[i], f, atol=1e-5)
            assert int(mem.last_visit[i]) == t


PROTOTYPES = np.random.default_rng(2).normal(size=(5, DIM))
OP_NAMES = ["step", "step", "step", "goal", "forget", "start"]
OPS = st.tuples(st.sampled_from(OP_NAMES), st.integers(0, 2**31 - 1))


@settings(max_examples=40, deadline=None)
@given(ops=st.lists(OPS, min_size=8, max_size=40), fraction=st.sampled_from([0.2, 0.3, 0.5, 0.7]))
def test_random_sequences_match_reference_and_keep_invariants(ops, fraction):
    ref = ReferenceMap(SMALL.capacity, SMALL.threshold)
    first = PROTOTYPES[0]
    ref.start(first, 0)
    mem = start(mm.empty_memory(SMALL.capacity, DIM), first.astype(np.float32), 0)
    for t, (op, seed) in enumerate(ops, start=1):
        rng = np.random.default_rng(seed)
        if op == "forget":
            attention = rng.random(SMALL.capacity).astype(np.float32)
            before = int(mm.num_forgotten(mem))
            mem = forget(mem, attention, fraction)
            ref.forget(attention, fraction)
            target = int(np.floor(Fraction(str(fraction)) * int(mm.num_nodes(mem))))
            assert int(mm.num_forgotten(mem)) == max(before, target)
        else:
            noise = rng.choice([0.0, 0.2, 0.5, 2.0]) * rng.normal(size=DIM)
            e = PROTOTYPES[rng.integers(len(PROTOTYPES))] + noise
            if op == "start":
                ref.start(e, t)
            else:
                kind, node = ref.localize(e, t)
            if op == "goal":
                ref.forgotten.clear()
            mem, loc = step(mem, e.astype(np.float32), t, op == "start", op == "goal", cfg=SMALL)
            if op != "start":
                assert (int(loc.kind), int(loc.node)) == (kind, node)
        check_invariants(mem)
        ref.assert_matches(mem)
