"""Train/test split policies for exported datasets.

Neighbouring camera frames of a TDCR recording are nearly identical and every sample carries a
history window of past tendon states, so a random per-frame split leaks: a test sample's window
holds the very tendon samples a training sample was built from. The default policy therefore
splits whole blocks (motion cycles, or fixed time blocks when the recording has no cycle index)
and then drops the samples at block borders whose window would reach into the other split.
The paper's random 8:2 split stays available for comparison; the manifest records which was used.

Everything here is pure numpy on per-sample tables, deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

POLICIES = ("blocked", "random", "per-load", "leave-one-load-out")


class SplitError(ValueError):
    """A split policy that cannot be applied to the given samples."""


@dataclass(frozen=True)
class SplitPolicy:
    kind: str = "blocked"            # one of POLICIES
    test_fraction: float = 0.2       # the paper's 8:2
    val_fraction: float = 0.0        # a validation split carved from the rest the same way (0: none)
    seed: int = 0
    block_by: str = "auto"           # "auto" (cycles if recorded, else time), "cycle", "time"
    block_s: float = 5.0             # time-block length when blocking by time
    test_load: str | None = None     # leave-one-load-out: the held-out load condition

    def validate(self) -> None:
        if self.kind not in POLICIES:
            raise SplitError(f"split policy {self.kind!r} unknown (choose from {', '.join(POLICIES)})")
        if not 0.0 < self.test_fraction < 1.0 and self.kind in ("blocked", "random", "per-load"):
            raise SplitError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        if not 0.0 <= self.val_fraction < 1.0 - (self.test_fraction if self.kind != "leave-one-load-out" else 0):
            raise SplitError(f"val_fraction must be in [0, 1 - test_fraction), got {self.val_fraction}")
        if self.block_by not in ("auto", "cycle", "time"):
            raise SplitError(f"block_by must be auto, cycle or time, got {self.block_by!r}")
        if not self.block_s > 0:
            raise SplitError(f"block_s must be > 0, got {self.block_s}")
        if self.kind == "leave-one-load-out" and not self.test_load:
            raise SplitError("leave-one-load-out needs the held-out load (test_load, --test-load)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SampleTable:
    """What a split needs to know about each candidate sample (all arrays length N)."""

    session: np.ndarray      # int, index of the source session
    load: np.ndarray         # str, load condition name
    t_ns: np.ndarray         # int64, frame time
    t0_ns: np.ndarray        # int64, start of the sample's history window (<= t_ns)
    cycle: np.ndarray        # int, motion-cycle index (1-based; 0 = none)

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class SplitResult:
    names: list[str]                 # split names, in manifest order
    assign: np.ndarray               # int [N]: index into names, -1 = dropped at a block border
    block: np.ndarray                # int [N]: block id (unique over the whole export)
    block_kind: dict[int, str]       # session -> "cycle" | "time" | "sample"
    purged: int = 0                  # samples dropped so that windows do not cross splits
    overlapping: int = 0             # test samples whose window overlaps a training window (random)
    info: dict = field(default_factory=dict)


def _blocks(table: SampleTable, policy: SplitPolicy) -> tuple[np.ndarray, dict[int, str]]:
    """Block id per sample: runs of one motion cycle, or fixed time blocks, per session."""
    block = np.full(len(table), -1, dtype=np.int64)
    kinds: dict[int, str] = {}
    next_id = 0
    block_ns = int(round(policy.block_s * 1e9))
    for s in np.unique(table.session):
        idx = np.flatnonzero(table.session == s)
        idx = idx[np.argsort(table.t_ns[idx], kind="stable")]
        cycles = table.cycle[idx]
        has_cycles = len(np.unique(cycles[cycles > 0])) >= 2
        use_cycles = policy.block_by == "cycle" or (policy.block_by == "auto" and has_cycles)
        if use_cycles and not has_cycles:
            raise SplitError(f"session {int(s)}: block_by=cycle but the recording has fewer than two "
                             f"motion cycles in /rig/frame_sync.cycle; use block_by=time")
        if use_cycles:
            key = cycles
        else:
            key = (table.t_ns[idx] - table.t_ns[idx[0]]) // block_ns
        kinds[int(s)] = "cycle" if use_cycles else "time"
        # a block is a maximal run of one key in time order (cycle-0 stretches before and after
        # the program become their own blocks)
        starts = np.r_[True, key[1:] != key[:-1]]
        run = np.cumsum(starts) - 1
        block[idx] = next_id + run
        next_id += int(run[-1]) + 1 if len(run) else 0
    return block, kinds


def _pick_test_blocks(block_ids: np.ndarray, sizes: np.ndarray, frac: float,
                      rng: np.random.Generator, what: str) -> set[int]:
    """Seeded choice of whole blocks whose sample count comes close to frac of the total.

    Blocks are visited in a seeded random order and taken when they bring the test count
    closer to the target; at least one block goes to each side.
    """
    if len(block_ids) < 2:
        raise SplitError(f"{what}: only {len(block_ids)} block(s); a blocked split needs at least two "
                         f"(record more motion cycles, use a shorter --block-s, or --split random)")
    order = rng.permutation(len(block_ids))
    target = frac * sizes.sum()
    chosen: list[int] = []
    total = 0
    for j in order:
        if len(chosen) == len(block_ids) - 1:
            break
        if abs(total + sizes[j] - target) < abs(total - target):
            chosen.append(int(j))
            total += sizes[j]
    if not chosen:                       # every block alone overshoots: take the smallest
        chosen = [int(order[np.argmin(sizes[order])])]
    return {int(block_ids[j]) for j in chosen}


def _purge(table: SampleTable, assign: np.ndarray, names: list[str]) -> int:
    """Drop samples whose window [t0, t] intersects a window of a more precious split (per session).

    Test windows are all kept, then validation windows; a training (or validation) sample is
    dropped when it shares any instant with a test (or validation) window, so afterwards no
    tendon sample or frame is seen by two splits. Returns the number dropped.
    """
    kind = np.array([n.split("_", 1)[0] for n in names])
    purged = 0
    for keep, victims in (("test", ("train", "val")), ("val", ("train",))):
        purged += _purge_pass(table, assign, kind == keep, np.isin(kind, victims))
    return purged


def _purge_pass(table: SampleTable, assign: np.ndarray, protected: np.ndarray, victim: np.ndarray) -> int:
    if not protected.any() or not victim.any():
        return 0
    purged = 0
    for s in np.unique(table.session):
        sel = (table.session == s) & (assign >= 0)
        is_test = np.zeros(len(assign), bool)
        is_vic = np.zeros(len(assign), bool)
        is_test[sel] = protected[assign[sel]]
        is_vic[sel] = victim[assign[sel]]
        te = np.flatnonzero(sel & is_test)
        tr = np.flatnonzero(sel & is_vic)
        if not len(te) or not len(tr):
            continue
        # merge the test windows into disjoint intervals, then test each training window
        order = np.argsort(table.t0_ns[te], kind="stable")
        lo, hi = table.t0_ns[te][order], table.t_ns[te][order]
        m_lo, m_hi = [int(lo[0])], [int(hi[0])]
        for a, b in zip(lo[1:].tolist(), hi[1:].tolist()):
            if a <= m_hi[-1]:
                m_hi[-1] = max(m_hi[-1], b)
            else:
                m_lo.append(a)
                m_hi.append(b)
        m_lo_a, m_hi_a = np.array(m_lo, np.int64), np.array(m_hi, np.int64)
        # the last merged interval starting at or before the training window's end
        k = np.searchsorted(m_lo_a, table.t_ns[tr], side="right") - 1
        hit = (k >= 0) & (m_hi_a[np.clip(k, 0, None)] >= table.t0_ns[tr])
        assign[tr[hit]] = -1
        purged += int(hit.sum())
    return purged


def _require_both(table: SampleTable, assign: np.ndarray, names: list[str], loads: list[str],
                  want: set[str]) -> None:
    for load in loads:
        present = {names[a] for a in np.unique(assign[(table.load.astype(str) == load) & (assign >= 0)])}
        kinds = {n.split("_", 1)[0] for n in present}
        if not want <= kinds:
            raise SplitError(f"load {load!r}: after dropping the samples whose history windows reach "
                             f"across the block borders, no {'/'.join(sorted(want - kinds))} "
                             f"sample is left; the blocks are too short for the history window "
                             f"(record longer motion cycles, use a longer --block-s or a shorter history)")


def count_overlaps(table: SampleTable, assign: np.ndarray, test: set[int]) -> int:
    """Number of test samples whose history window overlaps any non-test sample's window."""
    n = 0
    for s in np.unique(table.session):
        idx = np.flatnonzero((table.session == s) & (assign >= 0))
        idx = idx[np.argsort(table.t_ns[idx], kind="stable")]
        t = table.t_ns[idx]
        t0 = table.t0_ns[idx]
        is_test = np.isin(assign[idx], list(test))
        tr_t, tr_t0 = t[~is_test], t0[~is_test]
        if not len(tr_t):
            continue
        for k in np.flatnonzero(is_test):
            # intervals [t0, t] intersect iff t0_a <= t_b and t0_b <= t_a
            if np.any((t0[k] <= tr_t) & (tr_t0 <= t[k])):
                n += 1
    return n


def assign_splits(table: SampleTable, policy: SplitPolicy) -> SplitResult:
    """Give every sample a split (or -1 when dropped at a block border)."""
    policy.validate()
    n = len(table)
    rng = np.random.default_rng(policy.seed)
    loads = sorted({str(x) for x in table.load})
    assign = np.full(n, -1, dtype=np.int64)

    val = policy.val_fraction > 0
    parts = ("train", "val", "test") if val else ("train", "test")

    if policy.kind == "random":
        names = list(parts)
        perm = rng.permutation(n)
        n_test = int(round(policy.test_fraction * n))
        n_val = int(round(policy.val_fraction * n))
        if n >= 2:
            n_test = min(max(n_test, 1), n - 1)
        assign[:] = 0
        assign[perm[:n_test]] = names.index("test")
        if val:
            assign[perm[n_test:n_test + n_val]] = names.index("val")
        block = np.arange(n, dtype=np.int64)
        res = SplitResult(names, assign, block, {int(s): "sample" for s in np.unique(table.session)})
        res.overlapping = count_overlaps(table, assign, {names.index("test")})
        return res

    block, kinds = _blocks(table, policy)
    info: dict = {}
    if policy.kind == "leave-one-load-out":
        if policy.test_load not in loads:
            raise SplitError(f"held-out load {policy.test_load!r} is not among the sessions' loads {loads}")
        if len(loads) < 2:
            raise SplitError(f"leave-one-load-out needs sessions of at least two loads, have {loads}")
        names = list(parts)
        assign[:] = np.where(table.load.astype(str) == policy.test_load, names.index("test"), 0)
        info["test_load"] = policy.test_load
        strata = [(load, None) for load in loads if load != policy.test_load] if val else []
    elif policy.kind == "blocked":          # stratified by load: each load gives its test share
        names = list(parts)
        strata = [(load, policy.test_fraction) for load in loads]
    else:                                   # per-load: a train/test pair per load condition
        names = [f"{part}_{load}" for load in loads for part in parts]
        strata = [(load, policy.test_fraction) for load in loads]
    test_blocks_all: list[int] = []
    val_blocks_all: list[int] = []
    for load, test_frac in strata:
        sel = table.load.astype(str) == load
        prefix = f"_{load}" if policy.kind == "per-load" else ""
        train_i = names.index("train" + prefix)
        ids, sizes = np.unique(block[sel], return_counts=True)
        test_blocks: set[int] = set()
        if test_frac is not None:
            test_blocks = _pick_test_blocks(ids, sizes, test_frac, rng, f"load {load!r}")
        rest = ~np.isin(ids, sorted(test_blocks))
        val_blocks: set[int] = set()
        if val:
            total = sizes.sum()
            frac = policy.val_fraction * total / max(int(sizes[rest].sum()), 1)
            val_blocks = _pick_test_blocks(ids[rest], sizes[rest], frac, rng, f"load {load!r} (validation)")
        test_blocks_all += sorted(test_blocks)
        val_blocks_all += sorted(val_blocks)
        b = block[sel]
        a = np.full(len(b), train_i)
        if val:
            a[np.isin(b, sorted(val_blocks))] = names.index("val" + prefix)
        if test_blocks:
            a[np.isin(b, sorted(test_blocks))] = names.index("test" + prefix)
        assign[sel] = a
    info["test_blocks"] = test_blocks_all
    if val:
        info["val_blocks"] = val_blocks_all
    res = SplitResult(names, assign, block, kinds, info=info)
    res.purged = _purge(table, assign, names)
    if policy.kind != "leave-one-load-out":
        _require_both(table, assign, names, loads, set(parts))
    return res
