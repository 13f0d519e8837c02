"""Collation into bucketed `Batch`es, batch generators, the prefetching iterator with
state/restore, the preprocessing cache and `adapt_jax.data.load` dispatch."""
from __future__ import annotations

import dataclasses
import importlib.util
import os

import numpy as np
import pytest

import adapt_jax.data as data
from adapt_jax.data import (
    BucketSpec,
    Bucketer,
    DataError,
    Lane,
    PrefetchIterator,
    Scene,
    batches,
    bucket_size,
    collate,
    vectorize,
)
from adapt_jax.data.augment import augment
from adapt_jax.data import cache
from adapt_jax.data.cache import SceneCache, cache_key, cached, write_cache

T_OBS, T_FUT = 6, 4


def random_scene(rng: np.random.Generator, n_agents: int, n_lanes: int, name: str = "") -> Scene:
    T = T_OBS + T_FUT
    start = rng.uniform(-20, 20, size=(n_agents, 1, 2))
    vel = rng.normal(size=(n_agents, 1, 2))
    pos = start + vel * np.arange(T)[None, :, None] + 0.1 * rng.normal(size=(n_agents, T, 2))
    valid = rng.random((n_agents, T)) > 0.1
    valid[0] = True
    pos[~valid] = np.nan
    lanes = []
    for _ in range(n_lanes):
        p = int(rng.integers(2, 11))
        lanes.append(Lane(rng.uniform(-30, 30, size=(1, 2)) + np.cumsum(rng.normal(size=(p, 2)), 0),
                          int(rng.choice([-1, 1])), int(rng.choice([-1, 0, 1])), int(rng.choice([-1, 1]))))
    return Scene(
        scenario_id=name or f"r{n_agents}-{n_lanes}-{rng.integers(1 << 30)}",
        agent_ids=np.array([str(i) for i in range(n_agents)]),
        agent_types=np.array(["OTHERS"] * n_agents),
        positions=pos,
        valid=valid,
        num_observed=T_OBS,
        timestamps=0.1 * np.arange(T),
        lanes=lanes,
        scored=rng.random(n_agents) > 0.5,
        focal=0,
        source=f"{name or 'random'}.csv",
    ).validate()


def vscenes(n: int, seed: int = 0, agents=(1, 12), lanes=(0, 40)) -> list:
    rng = np.random.default_rng(seed)
    return [
        vectorize(random_scene(rng, int(rng.integers(*agents)), int(rng.integers(*lanes)), f"s{seed}-{i}"))
        for i in range(n)
    ]


def assert_same_batch(a, b):
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


# ------------------------------------------------------------------- collate
def test_bucket_size():
    assert bucket_size(5, (8, 16)) == 8 and bucket_size(8, (8, 16)) == 8 and bucket_size(9, (8, 16)) == 16
    assert bucket_size(17, (8, 16)) is None and bucket_size(17, (8, 16), grow=True) == 32
    assert bucket_size(3, ()) == 3
    with pytest.raises(ValueError):
        BucketSpec(agents=(16, 8))


def test_collate_pads_to_batch_max_and_keeps_values():
    vs = vscenes(3, seed=1)
    b = collate(vs)
    A = max(v.num_agents for v in vs)
    L = max(v.num_lanes for v in vs)
    assert b.shape == dict(B=3, A=A, Va=T_OBS - 1, L=max(L, 1), Vl=9, T=T_FUT)
    b.validate()
    for i, v in enumerate(vs):
        a, l = v.num_agents, v.num_lanes
        np.testing.assert_array_equal(b.agent_vectors[i, :a], v.agent_vectors)
        np.testing.assert_array_equal(b.agent_vector_mask[i, :a], v.agent_vector_mask)
        np.testing.assert_array_equal(b.lane_vectors[i, :l], v.lane_vectors)
        np.testing.assert_array_equal(b.meta[i, :a], v.meta)
        np.testing.assert_array_equal(b.targets[i, :a], v.targets)
        np.testing.assert_array_equal(b.target_valid[i, :a], v.target_valid)
        np.testing.assert_array_equal(b.scored[i, :a], v.scored)
        assert b.agent_mask[i].tolist() == [True] * a + [False] * (A - a)
        assert b.lane_mask[i].sum() == l and b.lane_mask[i, :l].all()
        # padding is zero with the mask off
        assert not b.agent_vectors[i, a:].any() and not b.agent_vector_mask[i, a:].any()
        assert not b.lane_vectors[i, l:].any() and not b.lane_vector_mask[i, l:].any()
        assert not b.meta[i, a:].any() and not b.scored[i, a:].any() and not b.target_valid[i, a:].any()
    assert b.agent_vectors.dtype == np.float32 and b.agent_mask.dtype == np.bool_


def test_collate_picks_smallest_bucket_and_pads_batch_axis():
    rng = np.random.default_rng(2)
    vs = [vectorize(random_scene(rng, 5, 40)), vectorize(random_scene(rng, 9, 3))]
    vs[0] = dataclasses.replace(vs[0])  # plain copy
    assert max(v.num_agents for v in vs) == 9
    b = collate(vs, BucketSpec(agents=(8, 16, 32), lanes=(32, 64, 128)), batch_size=4)
    L = max(v.num_lanes for v in vs)
    assert b.shape == dict(B=4, A=16, Va=T_OBS - 1, L=32 if L <= 32 else 64, Vl=9, T=T_FUT)
    for name in ("agent_vector_mask", "lane_vector_mask", "agent_mask", "lane_mask", "target_valid", "scored"):
        assert not getattr(b, name)[2:].any(), name
    assert not b.agent_vectors[2:].any() and not b.lane_vectors[2:].any() and not b.targets[2:].any()
    b.validate()
    with pytest.raises(ValueError, match="batch_size"):
        collate(vs, batch_size=1)
    with pytest.raises(ValueError):
        collate([])


def test_oversize_scene_raises_or_grows():
    rng = np.random.default_rng(3)
    big = vectorize(random_scene(rng, 20, 2, "big-one"))
    small = vectorize(random_scene(rng, 3, 2, "small"))
    spec = BucketSpec(agents=(4, 8), lanes=(8,))
    with pytest.raises(DataError, match=r"big-one\.csv.*big-one has 20 agents.*largest bucket 8"):
        collate([small, big], spec)
    grown = collate([small, big], dataclasses.replace(spec, grow=True))
    assert grown.shape["A"] == 32  # next power of two, nothing truncated
    np.testing.assert_array_equal(grown.agent_vectors[1, :20], big.agent_vectors)


def test_batches_generator_and_bucketer():
    vs = vscenes(23, seed=4)
    spec = BucketSpec(agents=(4, 16), lanes=(16, 64))
    out = list(batches(vs, 5, spec, with_scenes=True))
    assert [len(s) for _, s in out] == [5, 5, 5, 5, 3]
    assert all(b.shape["B"] == 5 for b, _ in out)
    assert [x.scenario_id for _, s in out for x in s] == [v.scenario_id for v in vs]
    assert len(list(batches(vs, 5, spec, drop_last=True))) == 4
    # by bucket: every batch is exactly its scenes' own bucket, every scene once
    grouped = list(batches(vs, 4, spec, by_bucket=True, with_scenes=True))
    seen = []
    for b, group in grouped:
        keys = {Bucketer(4, spec).key(x) for x in group}
        assert len(keys) == 1
        A, Va, L, Vl, T = keys.pop()
        assert (b.shape["A"], b.shape["L"]) == (A, L)
        seen += [x.scenario_id for x in group]
    assert sorted(seen) == sorted(v.scenario_id for v in vs)
    assert len({tuple(b.shape.values()) for b, _ in grouped}) <= spec.num_shapes() == 4


# ---------------------------------------------------------- prefetch iterator
def test_prefetch_iterator_order_state_restore():
    ds = vscenes(22, seed=5)
    spec = BucketSpec(agents=(16,), lanes=(64,))
    kw = dict(batch_size=4, spec=spec, seed=11, augment=augment, with_scenes=True)
    with PrefetchIterator(ds, **kw) as it:
        assert it.batches_per_epoch == 6
        first = [next(it) for _ in range(8)]  # crosses into epoch 1
        state = it.state()
        assert state == dict(epoch=1, index=2, seed=11)
        expected = [next(it) for _ in range(7)]
    # epoch 0 visits each scene once, in the seeded permutation
    ids = [x.scenario_id for _, s in first[:6] for x in s]
    assert sorted(ids) == sorted(v.scenario_id for v in ds)
    assert ids == [ds[i].scenario_id for i in np.random.default_rng([11, 0]).permutation(22)]
    ids1 = [x.scenario_id for _, s in first[6:] + expected[:4] for x in s]
    assert ids1 == [ds[i].scenario_id for i in np.random.default_rng([11, 1]).permutation(22)] != ids
    assert first[5][0].agent_mask[2:].sum() == 0  # last batch of the epoch: 2 scenes + 2 empty
    with PrefetchIterator(ds, **dict(kw, seed=0)) as again:
        next(again)
        again.restore(state)
        assert again.seed == 11
        resumed = [next(again) for _ in range(7)]
    for (b1, s1), (b2, s2) in zip(expected, resumed):
        assert_same_batch(b1, b2)
        assert [x.scenario_id for x in s1] == [x.scenario_id for x in s2]
    with pytest.raises(ValueError):
        PrefetchIterator(ds, 4).restore(dict(epoch=0, index=6, seed=0))


def _group_totals(counts, perm, groups):
    return np.stack([counts[perm][groups == g].sum(0) for g in np.unique(groups)])


def test_slot_groups_are_pack_budget_groups_and_balance_evens_them_out():
    from adapt_jax.data.batching import balance_batch, balance_order, batch_counts
    from adapt_jax.model.subgraph import pack_budget, round_up_budget, slot_groups

    rng = np.random.default_rng(0)
    B, G, M = 32, 2, 4
    mask = rng.random((B, 30, 9)) < rng.random((B, 1, 1)) ** 2  # scenes of very different fill
    groups = slot_groups(B, G, M)
    assert np.bincount(groups).tolist() == [B // (G * M)] * (G * M)
    need = max(mask[groups == g].sum() for g in range(G * M))  # the groups pack_budget counts
    assert pack_budget(mask, G, M) == (G, min(round_up_budget(need), mask[0].size * B // (G * M)))

    counts = np.stack([mask.reshape(B, -1).sum(1), mask.any(2).sum(1)], 1).astype(float)
    perm = balance_order(counts, groups)
    assert sorted(perm.tolist()) == list(range(B))  # a placement of every scene once
    before, after = _group_totals(counts, np.arange(B), groups), _group_totals(counts, perm, groups)
    assert np.all(after.max(0) <= before.max(0))
    assert np.all(after.max(0) <= 1.15 * after.mean(0))  # near the mean: 1.0 is the best possible
    assert np.array_equal(balance_order(counts, groups), perm)  # deterministic

    batch = collate(vscenes(8, seed=3, lanes=(0, 30)), BucketSpec(agents=(16,), lanes=(32,)))
    g2 = slot_groups(8, 2, 2)
    moved = balance_batch(batch, g2)
    p2 = balance_order(batch_counts(batch), g2)
    for f in dataclasses.fields(batch):
        np.testing.assert_array_equal(getattr(moved, f.name), np.asarray(getattr(batch, f.name))[p2])
    with pytest.raises(ValueError, match="equal size"):
        balance_order(np.ones((3, 1)), np.array([0, 0, 1]))


def test_prefetch_iterator_balance_keeps_each_batch_scenes():
    from adapt_jax.data.batching import balance_order, scene_counts
    from adapt_jax.model.subgraph import slot_groups

    ds = vscenes(16, seed=7, lanes=(0, 40))
    spec = BucketSpec(agents=(16,), lanes=(64,))
    groups = slot_groups(8, 2, 2)
    plain = list(PrefetchIterator(ds, 8, spec, seed=2, epochs=1, with_scenes=True))
    balanced = list(PrefetchIterator(ds, 8, spec, seed=2, epochs=1, with_scenes=True, balance=groups))
    for (_, s0), (b1, s1) in zip(plain, balanced):
        assert sorted(x.scenario_id for x in s0) == sorted(x.scenario_id for x in s1)
        perm = balance_order(np.stack([scene_counts(x) for x in s0]), groups)
        assert [x.scenario_id for x in s1] == [s0[i].scenario_id for i in perm]
        assert_same_batch(b1, collate(s1, spec, 8))
    with pytest.raises(ValueError, match="slots"):
        PrefetchIterator(ds, 4, balance=groups)


def test_prefetch_iterator_finite_epochs_and_errors():
    ds = vscenes(9, seed=6)
    it = PrefetchIterator(ds, 4, epochs=2, drop_last=True, shuffle=False, with_scenes=True)
    got = list(it)
    assert len(got) == 4 and it.state() == dict(epoch=2, index=0, seed=0)
    assert [x.scenario_id for x in got[0][1]] == [v.scenario_id for v in ds[:4]]

    def broken(vs, rng):
        raise RuntimeError("augment failed")

    with PrefetchIterator(ds, 4, augment=broken) as it:
        with pytest.raises(RuntimeError, match="augment failed"):
            next(it)


# ------------------------------------------------------------------- cache
def assert_same_scene(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, f.name


def test_cache_round_trip(tmp_path):
    vs = vscenes(7, seed=7)
    cache = write_cache(vs, tmp_path / "c", shard_size=3, progress=False)
    assert len(cache) == 7
    assert sorted(os.listdir(tmp_path / "c")) == ["manifest.json", "shard-00000.npz", "shard-00001.npz",
                                                 "shard-00002.npz"]  # no temporary left over
    for a, b in zip(vs, cache):
        assert_same_scene(a, b.widened())
    assert cache[4].narrow  # stored without the zero columns, read back narrow
    assert_same_scene(cache[4].widened(), vs[4])
    assert_same_scene(cache[-1].widened(), vs[-1])
    with pytest.raises(IndexError):
        cache[7]
    # usable as a PrefetchIterator dataset
    with PrefetchIterator(cache, 3, seed=1) as it1, PrefetchIterator(vs, 3, seed=1) as it2:
        for _ in range(3):
            assert_same_batch(next(it1), next(it2))
    cache.close()
    os.remove(tmp_path / "c" / "manifest.json")  # an unfinished build is not a cache
    with pytest.raises(DataError, match="manifest"):
        SceneCache(tmp_path / "c")


def test_cached_parses_sources_once(tmp_path, monkeypatch):
    rng = np.random.default_rng(8)
    scenes = [random_scene(rng, 4, 5, f"c{i}") for i in range(5)]
    bad = dataclasses.replace(scenes[0], scenario_id="nofocal", focal=None)
    calls = []

    def fake_load(format, path=None, **options):
        calls.append((format, str(path), options))
        yield from scenes + [bad]

    monkeypatch.setattr(data, "load", fake_load)
    src = tmp_path / "src.csv"
    src.write_text("x")
    kw = dict(load_options=dict(a=1), vectorize_options=dict(max_lane_distance=30.0), progress=False)
    with pytest.warns(UserWarning) as record:
        c1 = cached("synthetic", src, tmp_path / "cache", **kw)
    messages = [str(w.message) for w in record]
    assert any("nofocal" in m and "c0.csv" in m for m in messages) and any("1 scene(s)" in m for m in messages)
    assert len(c1) == 5 and c1.manifest["failures"] == 1
    assert calls == [("synthetic", str(src), dict(a=1))]
    c2 = cached("synthetic", src, tmp_path / "cache", **kw)  # a second epoch/run: no parsing
    assert len(calls) == 1 and c2.root == c1.root
    for s, v in zip(scenes, c2):
        assert_same_scene(vectorize(s, max_lane_distance=30.0), v.widened())
    # other options or a changed source get another key
    with pytest.warns(UserWarning):
        c3 = cached("synthetic", src, tmp_path / "cache", **dict(kw, vectorize_options={}))
    assert c3.root != c1.root and len(calls) == 2
    assert cache_key([src], {"a": 1}) != cache_key([src], {"a": 2})
    k = cache_key([src], {})
    src.write_text("changed")
    assert cache_key([src], {}) != k


def test_cache_key_sees_every_file_under_a_folder_and_the_maps(tmp_path):
    root = tmp_path / "release"
    (root / "recorded_trackfiles" / "SC").mkdir(parents=True)
    (root / "maps").mkdir()
    f = root / "recorded_trackfiles" / "SC" / "vehicle_tracks_000.csv"
    f.write_text("a")
    m = root / "maps" / "SC.osm"
    m.write_text("<osm/>")
    folder = root / "recorded_trackfiles"

    def key():
        return cache_key([folder], {}, cache.map_paths("interaction", [folder], {}), skip=root / "cache")

    keys = [key()]
    f.write_text("b")  # edited in place, two levels down: the folder's own stat is unchanged
    os.utime(f, ns=(1, 1))
    keys.append(key())
    (root / "recorded_trackfiles" / "SC" / "vehicle_tracks_001.csv").write_text("c")
    keys.append(key())
    m.write_text("<osm></osm>")  # the map the reader resolves by default
    keys.append(key())
    assert len(set(keys)) == 4
    (root / "cache" / "x").mkdir(parents=True)  # a cache inside the sources does not count
    (root / "cache" / "x" / "manifest.json").write_text("{}")
    assert key() == keys[-1]
    other = tmp_path / "maps2"
    other.mkdir()
    (other / "SC.osm").write_text("<osm/>")
    assert cache.map_paths("interaction", [folder], dict(map_path=other)) == [other]


def test_cached_extra_focals(tmp_path, monkeypatch):
    rng = np.random.default_rng(9)
    s = random_scene(rng, 6, 3, "ext")
    valid = np.ones_like(s.valid)
    pos = np.cumsum(np.full(s.positions.shape, 2.0), axis=1)  # everyone moves 2.8 m per step
    pos[0] = 0.0  # the focal stays; every other agent moves > 6 m
    s = dataclasses.replace(s, valid=valid, positions=pos + np.arange(6)[:, None, None])
    monkeypatch.setattr(data, "load", lambda format, path=None, **o: iter([s]))
    c = cached("synthetic", None, tmp_path, extra_focals=True, progress=False)
    assert [v.agent_index[0] for v in c] == [0, 1, 2, 3, 4, 5]


def test_max_scenes_takes_the_same_samples_with_and_without_the_cache(tmp_path, monkeypatch):
    from adapt_jax.config import DataConfig
    from adapt_jax.train import _vectorized

    rng = np.random.default_rng(9)
    s = random_scene(rng, 6, 3, "ext")
    pos = np.cumsum(np.full(s.positions.shape, 2.0), axis=1)
    pos[0] = 0.0
    s = dataclasses.replace(s, valid=np.ones_like(s.valid), positions=pos + np.arange(6)[:, None, None])
    bad = dataclasses.replace(random_scene(rng, 3, 2, "bad"), focal=None)
    scenes = [bad, s, dataclasses.replace(s, scenario_id="ext2")]  # 1 failure, then 6 + 6 samples
    monkeypatch.setattr(data, "load", lambda format, path=None, **o: iter(scenes))
    got = {}
    for cache_dir in (None, tmp_path / "cache"):
        with pytest.warns(UserWarning):
            ds = _vectorized("synthetic", None, {}, DataConfig(format="synthetic", frame="agent", cache_dir=cache_dir),
                             extra_focals=True, max_scenes=8, progress=False, what="train")
        got[cache_dir is None] = [(v.scenario_id, int(v.agent_index[0])) for v in ds]
    assert got[True] == got[False] == [("ext", i) for i in range(6)] + [("ext2", 0), ("ext2", 1)]


# ------------------------------------------------------------------- dispatch
def test_load_dispatch_unknown_format():
    with pytest.raises(ValueError, match="argoverse1, av2, interaction, synthetic"):
        data.load("nuscenes", "x")
    assert set(data.FORMATS) == {"interaction", "av2", "argoverse1", "synthetic"}


@pytest.mark.skipif(importlib.util.find_spec("adapt_jax.data.synthetic") is None,
                    reason="adapt_jax.data.synthetic not available")
def test_synthetic_stream_has_few_batch_shapes():
    spec = BucketSpec(agents=(16, 32), lanes=(64, 128), grow=True)
    scenes = [vectorize(s) for s in data.load("synthetic", num_scenes=200, seed=0)]
    assert len(scenes) == 200
    for by_bucket in (False, True):
        shapes, real = [], 0
        for b in batches(scenes, 16, spec, by_bucket=by_bucket):
            b.validate()
            shapes.append(tuple(b.shape.values()))
            real += int(b.agent_mask.any(-1).sum())
        assert real == 200
        assert len(set(shapes)) <= 8, set(shapes)
        assert {s[0] for s in shapes} == {16}  # B fixed
