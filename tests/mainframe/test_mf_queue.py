"""The coordinator's FIFO queue: uniqueness, FIFO order, seeded tie-breaking, j, renumbering."""

from __future__ import annotations

import itertools
import random

from hypothesis import given, settings
from hypothesis import strategies as st

from mainframe.coordinator import MergeQueue

ROADS = ("main", "secondary")
car_ids = st.sampled_from([f"car{k}" for k in range(12)])
arrival_batch = st.lists(st.tuples(car_ids, st.sampled_from(ROADS)), max_size=5)
# a run: per step, the cars arriving and the cars leaving
steps = st.lists(st.tuples(arrival_batch, st.lists(car_ids, max_size=3)), min_size=1, max_size=25)


def run(seed: int, script: list) -> tuple[MergeQueue, list[list[str]]]:
    q = MergeQueue("z", random.Random(seed))
    admitted = []
    for k, (arrive, leave) in enumerate(script):
        q.remove(leave)
        admitted.append(q.admit(float(k), arrive))
    return q, admitted


@given(st.integers(0, 2**32), steps)
def test_that_identities_are_unique_and_positions_are_1_to_n(seed: int, script: list) -> None:
    q, _ = run(seed, script)
    entries = q.entries()
    assert len({e.car_id for e in entries}) == len(entries)
    assert [e.i for e in entries] == list(range(1, len(entries) + 1))


@given(st.integers(0, 2**32), steps)
def test_that_the_queue_is_fifo_across_steps_and_removals(seed: int, script: list) -> None:
    q = MergeQueue("z", random.Random(seed))
    order: list[str] = []  # reference model: a plain list, append on admit, delete on remove
    for k, (arrive, leave) in enumerate(script):
        q.remove(leave)
        order = [c for c in order if c not in set(leave)]
        added = q.admit(float(k), arrive)
        expected_new = {c for c, _ in arrive} - set(order)
        assert set(added) == expected_new
        order += added
        assert q.car_ids == order
        # every car admitted earlier is ahead of every car admitted later
        t = [e.t_entry_s for e in q.entries()]
        assert t == sorted(t)


@given(st.integers(0, 2**32), steps)
def test_that_j_names_the_road_relation_to_the_current_predecessor(seed: int, script: list) -> None:
    q, _ = run(seed, script)
    entries = q.entries()
    for k, e in enumerate(entries):
        expected = 1 if k == 0 or entries[k - 1].road == e.road else 2
        assert e.j == expected


@given(st.integers(0, 2**32), steps)
def test_that_seq_grows_on_every_change_and_only_then(seed: int, script: list) -> None:
    q = MergeQueue("z", random.Random(seed))
    for k, (arrive, leave) in enumerate(script):
        before, members = q.seq, q.car_ids
        removed = q.remove(leave)
        added = q.admit(float(k), arrive)
        changes = bool(removed) + bool(added)
        assert q.seq == before + changes
        if not changes:
            assert q.car_ids == members
    s1 = q.snapshot(1.0)
    s2 = q.snapshot(2.0)
    assert s1.seq == s2.seq and s1.entries == s2.entries  # a republication repeats the version


@given(st.integers(0, 2**32), st.lists(st.tuples(car_ids, st.sampled_from(ROADS)), min_size=2, max_size=6,
                                        unique_by=lambda a: a[0]), st.randoms())
def test_that_simultaneous_entries_depend_on_the_seed_not_on_arrival_order(seed: int, batch: list,
                                                                             rnd: random.Random) -> None:
    shuffled = list(batch)
    rnd.shuffle(shuffled)
    a = MergeQueue("z", random.Random(seed))
    b = MergeQueue("z", random.Random(seed))
    assert a.admit(0.0, batch) == b.admit(0.0, shuffled)


def test_that_simultaneous_entries_are_ordered_randomly_over_seeds() -> None:
    batch = [("a", "main"), ("b", "secondary"), ("c", "main")]
    seen = {tuple(MergeQueue("z", random.Random(seed)).admit(0.0, batch)) for seed in range(200)}
    assert seen == set(itertools.permutations("abc"))  # every order is possible
    counts = {p: 0 for p in seen}
    for seed in range(3000):
        counts[tuple(MergeQueue("z", random.Random(seed)).admit(0.0, batch))] += 1
    assert all(350 < n < 650 for n in counts.values()), counts  # ≈ uniform (500 each)


@settings(max_examples=50)
@given(st.integers(0, 2**32), steps)
def test_that_the_same_seed_replays_the_same_queue(seed: int, script: list) -> None:
    assert run(seed, script)[0].entries() == run(seed, script)[0].entries()


def test_that_the_first_car_has_j_1_and_a_car_behind_on_the_other_road_has_j_2() -> None:
    q = MergeQueue("z", random.Random(0))
    q.admit(0.0, [("m1", "main")])
    q.admit(1.0, [("s1", "secondary")])
    q.admit(2.0, [("s2", "secondary")])
    assert [(e.car_id, e.i, e.j) for e in q.entries()] == [("m1", 1, 1), ("s1", 2, 2), ("s2", 3, 1)]
    q.remove(["m1"])
    assert [(e.car_id, e.i, e.j) for e in q.entries()] == [("s1", 1, 1), ("s2", 2, 1)]


def test_that_cars_of_one_lane_entering_together_keep_the_order_they_drive_in() -> None:
    """A draw orders the lanes, never the cars of one lane: the car further into the zone is first
    (else the one behind it would be asked to pass first, and each would wait for the other)."""
    lanes = {"main": "main", "secondary": "secondary"}
    for seed in range(50):
        q = MergeQueue("z", random.Random(seed), lanes.__getitem__)
        order = q.admit(0.0, [("a", "main", 0.2), ("b", "main", 0.6), ("c", "secondary", 0.4), ("d", "main", 0.4)])
        mains = [c for c in order if c != "c"]
        assert mains == ["b", "d", "a"], (seed, order)
