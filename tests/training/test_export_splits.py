"""Split policies on per-sample tables: blocks, windows that never cross splits, seeds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from training.splits import SampleTable, SplitError, SplitPolicy, assign_splits

MS = 1_000_000


def table(sessions=2, frames=300, cycles=5, window_frames=10, loads=("free", "fe1"), period=33 * MS,
          with_cycles=True) -> SampleTable:
    rows = {"session": [], "load": [], "t": [], "t0": [], "cycle": []}
    for s in range(sessions):
        t = 10**15 * (s + 1) + np.arange(frames) * period
        rows["session"] += [s] * frames
        rows["load"] += [loads[s % len(loads)]] * frames
        rows["t"] += t.tolist()
        rows["t0"] += (t - (window_frames - 1) * period).tolist()
        cyc = 1 + np.arange(frames) * cycles // frames if with_cycles else np.zeros(frames, int)
        rows["cycle"] += list(cyc)
    return SampleTable(np.array(rows["session"]), np.array(rows["load"], dtype=object),
                       np.array(rows["t"], np.int64), np.array(rows["t0"], np.int64), np.array(rows["cycle"]))


def windows_disjoint(tab: SampleTable, assign: np.ndarray) -> bool:
    for s in np.unique(tab.session):
        sel = (tab.session == s) & (assign >= 0)
        for a in np.unique(assign[sel]):
            A = sel & (assign == a)
            B = sel & (assign != a)
            for t0, t in zip(tab.t0_ns[A], tab.t_ns[A]):
                if np.any((t0 <= tab.t_ns[B]) & (tab.t0_ns[B] <= t)):
                    return False
    return True


def test_blocked_by_cycle_is_stratified_and_leak_free():
    tab = table()
    res = assign_splits(tab, SplitPolicy())
    assert res.names == ["train", "test"]
    assert set(res.block_kind.values()) == {"cycle"}
    for load in ("free", "fe1"):
        sel = tab.load == load
        frac = np.mean(res.assign[sel & (res.assign >= 0)] == 1)
        assert 0.15 <= frac <= 0.25                      # one of five cycles per load
    assert windows_disjoint(tab, res.assign)
    # a test cycle costs at most a window of training samples at each of its borders
    assert 0 < res.purged <= 2 * 2 * 9
    assert res.purged == int(np.sum(res.assign < 0))


def test_time_blocks_without_cycles():
    tab = table(with_cycles=False)
    res = assign_splits(tab, SplitPolicy(block_s=2.0))
    assert set(res.block_kind.values()) == {"time"}
    assert len(np.unique(res.block)) == 2 * int(np.ceil(300 * 0.033 / 2.0))
    assert windows_disjoint(tab, res.assign)
    with pytest.raises(SplitError, match="block_by=cycle"):
        assign_splits(tab, SplitPolicy(block_by="cycle"))


def test_one_block_is_not_enough():
    tab = table(cycles=1)
    with pytest.raises(SplitError, match="only 1 block"):
        assign_splits(tab, SplitPolicy(block_by="auto", block_s=100.0))


def test_random_split_matches_the_paper_and_counts_leakage():
    tab = table()
    res = assign_splits(tab, SplitPolicy(kind="random", seed=7))
    assert np.sum(res.assign == 1) == round(0.2 * len(tab))
    assert res.purged == 0 and res.overlapping > 0
    again = assign_splits(tab, SplitPolicy(kind="random", seed=7))
    other = assign_splits(tab, SplitPolicy(kind="random", seed=8))
    assert np.array_equal(res.assign, again.assign) and not np.array_equal(res.assign, other.assign)


def test_seed_changes_the_test_cycles():
    tab = table(sessions=1, loads=("free",), cycles=10, frames=600)
    picks = {tuple(sorted(set(assign_splits(tab, SplitPolicy(seed=s)).block[
        assign_splits(tab, SplitPolicy(seed=s)).assign == 1]))) for s in range(6)}
    assert len(picks) > 1


def test_per_load_and_leave_one_load_out():
    tab = table(sessions=3, loads=("free", "fe1", "fe2"))
    res = assign_splits(tab, SplitPolicy(kind="per-load"))
    assert res.names == ["train_fe1", "test_fe1", "train_fe2", "test_fe2", "train_free", "test_free"]
    for i, name in enumerate(res.names):
        load = name.split("_", 1)[1]
        assert set(tab.load[res.assign == i]) == {load}
    assert windows_disjoint(tab, res.assign)
    lolo = assign_splits(tab, SplitPolicy(kind="leave-one-load-out", test_load="fe2"))
    assert set(tab.load[lolo.assign == 1]) == {"fe2"} and set(tab.load[lolo.assign == 0]) == {"free", "fe1"}
    assert lolo.purged == 0
    with pytest.raises(SplitError, match="held-out load"):
        SplitPolicy(kind="leave-one-load-out").validate()


@settings(max_examples=30, deadline=None)
@given(frames=st.integers(60, 300), cycles=st.integers(2, 8), wfrac=st.floats(0.0, 0.33),
       frac=st.floats(0.1, 0.5), seed=st.integers(0, 1000))
def test_blocked_windows_never_cross_splits(frames, cycles, wfrac, frac, seed):
    window = max(1, int(wfrac * (frames // cycles)))     # windows up to a third of a cycle
    tab = table(sessions=2, frames=frames, cycles=cycles, window_frames=window)
    res = assign_splits(tab, SplitPolicy(test_fraction=frac, seed=seed))
    assert windows_disjoint(tab, res.assign)
    for load in ("free", "fe1"):                      # both splits present for every load
        assert set(res.assign[tab.load == load]) == {0, 1} | ({-1} if res.purged else set())
        assert np.sum(res.assign[tab.load == load] == 1) >= frames // cycles - 1   # tests are kept


def test_blocks_shorter_than_the_window_are_refused():
    tab = table(sessions=1, loads=("free",), frames=40, cycles=6, window_frames=12)
    with pytest.raises(SplitError, match="too short for the history window"):
        assign_splits(tab, SplitPolicy(test_fraction=0.5, seed=1))


def test_a_big_first_block_does_not_swallow_the_test_share():
    # two cycles of very different length: the short one is the only sensible test block
    frames = 240
    tab = table(sessions=1, loads=("free",), frames=frames, cycles=1, window_frames=5)
    tab.cycle[:] = np.where(np.arange(frames) < 180, 1, 2)
    for seed in range(8):
        res = assign_splits(tab, SplitPolicy(seed=seed))
        assert set(tab.cycle[res.assign == 1]) == {2}


def test_validation_split_is_blocked_and_leak_free_too():
    tab = table(sessions=2, frames=400, cycles=10)
    res = assign_splits(tab, SplitPolicy(val_fraction=0.1, seed=2))
    assert res.names == ["train", "val", "test"]
    assert windows_disjoint(tab, res.assign)
    for i, frac in ((1, 0.1), (2, 0.2)):
        got = np.mean(res.assign[res.assign >= 0] == i)
        assert abs(got - frac) < 0.06
    # whole blocks: no block shared by two splits
    for b in np.unique(res.block):
        assert len(set(res.assign[(res.block == b) & (res.assign >= 0)])) <= 1
    rnd = assign_splits(tab, SplitPolicy(kind="random", val_fraction=0.1))
    assert np.sum(rnd.assign == 1) == round(0.1 * len(tab)) and np.sum(rnd.assign == 2) == round(0.2 * len(tab))
    per = assign_splits(tab, SplitPolicy(kind="per-load", val_fraction=0.1))
    assert per.names == ["train_fe1", "val_fe1", "test_fe1", "train_free", "val_free", "test_free"]
    lolo = assign_splits(tab, SplitPolicy(kind="leave-one-load-out", test_load="fe1", val_fraction=0.2))
    assert set(tab.load[lolo.assign == 1]) == {"free"} and set(tab.load[lolo.assign == 2]) == {"fe1"}
    assert windows_disjoint(tab, lolo.assign)
    with pytest.raises(SplitError, match="val_fraction"):
        SplitPolicy(val_fraction=0.9).validate()
