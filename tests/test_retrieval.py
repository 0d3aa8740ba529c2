"""Global-descriptor retrieval: exactness of flat search, chunking, approximate indexes, edge cases."""

from __future__ import annotations

import json

import faiss
import numpy as np
import pytest

from supergf.errors import SupergfError
from supergf.io.h5 import H5Writer
from supergf.io.text import read_pairs
from supergf.cli.main import main
from supergf.retrieval import INDEX_KINDS, PCA_IVF_PROBES, PCA_IVF_SHORTLIST
from supergf.retrieval import retrieve as retrieve_module
from supergf.retrieval.bf16 import Bf16FlatIndex
from supergf.retrieval.index import (AUTO_FLAT_MAX, BF16_FLAT_MIN, DescriptorIndex, IndexSettings, auto_kind,
                                     l2_normalise)
from supergf.retrieval.retrieve import RetrievalError, retrieve


def write_globals(path, descriptors: np.ndarray, prefix: str = "img") -> list[str]:
    names = [f"{prefix}/{i:05d}.jpg" for i in range(len(descriptors))]
    with H5Writer(path) as writer:
        for name, desc in zip(names, descriptors):
            writer.add(name, {"global_descriptor": desc.astype(np.float32)})
    return names


def clustered(rng: np.random.Generator, n: int, dim: int, clusters: int, spread: float = 0.3) -> np.ndarray:
    centres = rng.normal(size=(clusters, dim))
    return centres[rng.integers(0, clusters, n)] + spread * rng.normal(size=(n, dim))


def brute_force_pairs(q: np.ndarray, db: np.ndarray, q_names, db_names, k: int) -> list[tuple[str, str]]:
    sim = l2_normalise(q) @ l2_normalise(db).T
    order = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    return [(q_names[i], db_names[j]) for i in range(len(q_names)) for j in order[i]]


@pytest.fixture
def query_db(tmp_path, rng):
    db = rng.normal(size=(300, 64))
    queries = db[:40] + 0.5 * rng.normal(size=(40, 64))
    db_names = write_globals(tmp_path / "db.h5", db, "db")
    q_names = write_globals(tmp_path / "q.h5", queries, "q")
    return tmp_path, queries, db, q_names, db_names


def test_flat_equals_brute_force(query_db):
    root, queries, db, q_names, db_names = query_db
    out = retrieve(root / "q.h5", root / "db.h5", root / "pairs.txt", top_k=10)
    assert read_pairs(out) == brute_force_pairs(queries, db, q_names, db_names, 10)


def test_chunked_equals_unchunked(query_db):
    root = query_db[0]
    whole = read_pairs(retrieve(root / "q.h5", root / "db.h5", root / "a.txt", top_k=7, chunk_size=100_000))
    chunked = read_pairs(retrieve(root / "q.h5", root / "db.h5", root / "b.txt", top_k=7, chunk_size=7))
    assert chunked == whole
    assert len(whole) == 40 * 7


# ivf-pq's shortlist comes from codes of 8-d sub-vectors (12 for these 96-d ones): a few true
# neighbours fall out of it before the exact re-ranking (98.3 to 99.0 % kept over 3 seeds)
@pytest.mark.parametrize("kind, at_1, in_10", [("hnsw", 0.95, 0.98), ("ivf", 0.95, 0.98), ("ivf-pq", 0.97, 0.97)])
def test_approximate_index_recall_vs_flat(rng, kind, at_1, in_10):
    db = clustered(rng, 20_000, 96, clusters=200)
    queries = db[rng.choice(len(db), 300, replace=False)] + 0.3 * rng.normal(size=(300, 96))
    exact, approximate = DescriptorIndex(96, kind="flat"), DescriptorIndex(96, kind=kind, size=len(db))
    approximate.train(db[rng.choice(len(db), approximate.training_size, replace=False)])
    for index in (exact, approximate):
        index.add(db)
    _, truth = exact.search(queries, 1)
    _, found = approximate.search(queries, 10)
    recall_at_1 = np.mean(found[:, 0] == truth[:, 0])
    recall_in_10 = np.mean((found == truth).any(axis=1))
    assert recall_at_1 >= at_1, f"{kind} recall@1 vs flat {recall_at_1:.3f}"
    assert recall_in_10 >= in_10, f"{kind} recall@10 vs flat {recall_in_10:.3f}"


def low_rank(rng: np.random.Generator, n: int, dim: int, rank: int) -> np.ndarray:
    """Clustered rows whose variance lies in `rank` directions, as trained global descriptors' does."""
    basis = np.linalg.qr(rng.normal(size=(dim, rank)))[0].T
    return clustered(rng, n, rank, clusters=200) @ basis + 0.02 * rng.normal(size=(n, dim))


def _agrees_with_flat(rng, reduced: DescriptorIndex) -> None:
    """`reduced`, trained and filled with 20k low-rank 96-d rows, finds flat's first answer for >= 99 %
    of 300 noisy copies of them, with flat's similarities where it finds flat's neighbours."""
    db = low_rank(rng, 20_000, 96, rank=16)
    queries = db[rng.choice(len(db), 300, replace=False)] + 0.1 * rng.normal(size=(300, 96))
    exact = DescriptorIndex(96, kind="flat")
    reduced.train(db[rng.choice(len(db), reduced.training_size, replace=False)])
    for index in (exact, reduced):
        index.add(db)
    truth_scores, truth = exact.search(queries, 5)
    scores, found = reduced.search(queries, 5)
    assert np.mean(found[:, 0] == truth[:, 0]) >= 0.99
    same = found == truth
    np.testing.assert_allclose(scores[same], truth_scores[same], atol=1e-5)  # similarities, not distances


def test_pca_index_finds_flats_answers_on_low_rank_descriptors(rng, caplog):
    _agrees_with_flat(rng, DescriptorIndex(96, kind="pca", size=20_000))
    assert "variance" not in caplog.text


def test_pca_index_refuses_a_database_smaller_than_its_projection(tmp_path, rng):
    write_globals(tmp_path / "db.h5", rng.normal(size=(16, 64)), "db")
    write_globals(tmp_path / "q.h5", rng.normal(size=(3, 64)), "q")
    with pytest.raises(RetrievalError, match=r"db\.h5: index pca fits 16 .* not 16; use --index flat"):
        retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "pairs.txt", top_k=3, index="pca")
    assert not (tmp_path / "pairs.txt").exists()


def test_pca_index_warns_when_its_projection_drops_much_variance(rng, caplog):
    index = DescriptorIndex(96, kind="pca", size=5000)
    index.train(rng.normal(size=(index.training_size, 96)))
    assert "keep only" in caplog.text and "--index flat" in caplog.text


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_stage_runs_with_approximate_index(query_db, kind):
    root, queries, db, q_names, db_names = query_db
    pairs = read_pairs(retrieve(root / "q.h5", root / "db.h5", root / f"{kind}.txt", top_k=5, index=kind))
    expected = brute_force_pairs(queries, db, q_names, db_names, 5)
    assert len(pairs) == len(expected)
    assert np.mean([p in set(expected) for p in pairs]) >= 0.9


def test_same_file_excludes_self_matches(tmp_path, rng):
    db = rng.normal(size=(50, 32))
    names = write_globals(tmp_path / "g.h5", db)
    pairs = read_pairs(retrieve(tmp_path / "g.h5", tmp_path / "g.h5", tmp_path / "pairs.txt", top_k=3))
    assert len(pairs) == 50 * 3
    assert all(a != b for a, b in pairs)
    # each image is its own best match, so dropping it from the top 4 leaves the expected top 3
    with_self = brute_force_pairs(db, db, names, names, 4)
    assert pairs == [p for p in with_self if p[0] != p[1]]


def test_one_image_database(tmp_path, rng):
    write_globals(tmp_path / "one.h5", rng.normal(size=(1, 16)), "db")
    write_globals(tmp_path / "q.h5", rng.normal(size=(3, 16)), "q")
    pairs = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "one.h5", tmp_path / "p.txt", top_k=5))
    assert pairs == [(f"q/{i:05d}.jpg", "db/00000.jpg") for i in range(3)]
    with pytest.raises(RetrievalError, match=r"one\.h5: holds no image but the queries themselves"):
        retrieve(tmp_path / "one.h5", tmp_path / "one.h5", tmp_path / "self.txt", top_k=5)
    assert not (tmp_path / "self.txt").exists()  # no empty pairs file presented as a result


def test_top_k_larger_than_database(tmp_path, rng):
    write_globals(tmp_path / "db.h5", rng.normal(size=(4, 16)), "db")
    write_globals(tmp_path / "q.h5", rng.normal(size=(2, 16)), "q")
    pairs = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "p.txt", top_k=10))
    assert len(pairs) == 2 * 4


def test_mismatched_dims_name_both_files(tmp_path, rng):
    write_globals(tmp_path / "q.h5", rng.normal(size=(2, 16)), "q")
    write_globals(tmp_path / "db.h5", rng.normal(size=(3, 32)), "db")
    with pytest.raises(RetrievalError) as err:
        retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "p.txt", top_k=2)
    message = str(err.value)
    assert "q.h5" in message and "db.h5" in message and "16" in message and "32" in message


def test_image_lists_select_and_validate(tmp_path, rng):
    names = write_globals(tmp_path / "g.h5", rng.normal(size=(10, 16)))
    (tmp_path / "queries.txt").write_text("\n".join(names[:2]) + "\n")
    (tmp_path / "db.txt").write_text("\n".join(names[2:]) + "\n")
    pairs = read_pairs(
        retrieve(tmp_path / "g.h5", tmp_path / "g.h5", tmp_path / "p.txt", top_k=3,
                 query_list=tmp_path / "queries.txt", db_list=tmp_path / "db.txt")
    )
    assert {a for a, _ in pairs} == set(names[:2]) and {b for _, b in pairs} <= set(names[2:])
    (tmp_path / "bad.txt").write_text("nope.jpg\n")
    with pytest.raises(RetrievalError, match="nope.jpg"):
        retrieve(tmp_path / "g.h5", tmp_path / "g.h5", tmp_path / "p.txt", top_k=3, query_list=tmp_path / "bad.txt")


def test_cli(query_db, capsys):
    from supergf.cli.main import main

    root = query_db[0]
    status = main(["retrieve", "--query", str(root / "q.h5"), "--db", str(root / "db.h5"), "--top-k", "3",
                   "--index", "hnsw", "--out", str(root / "cli.txt")])
    assert status == 0
    assert len(read_pairs(root / "cli.txt")) == 40 * 3
    assert "120 pairs" in capsys.readouterr().out


@pytest.mark.parametrize("bf16_units", [True, False])
def test_auto_picks_by_database_size_and_query_arrival(monkeypatch, bf16_units):
    """Above flat's sizes "pca-ivf", whether or not the bf16 matmul makes flat faster."""
    from supergf.retrieval import index as index_module

    monkeypatch.setattr(index_module, "has_bf16_units", lambda device: bf16_units)
    batch = {size: auto_kind(size, "batch") for size in (1000, AUTO_FLAT_MAX["batch"], AUTO_FLAT_MAX["batch"] + 1,
                                                          BF16_FLAT_MIN)}
    assert batch == {1000: "flat", AUTO_FLAT_MAX["batch"]: "flat", AUTO_FLAT_MAX["batch"] + 1: "pca-ivf",
                     BF16_FLAT_MIN: "pca-ivf"}
    single = {size: auto_kind(size, "single") for size in (1000, AUTO_FLAT_MAX["single"], AUTO_FLAT_MAX["single"] + 1,
                                                            BF16_FLAT_MIN)}
    assert single == {1000: "flat", AUTO_FLAT_MAX["single"]: "flat", AUTO_FLAT_MAX["single"] + 1: "pca-ivf",
                      BF16_FLAT_MIN: "pca-ivf"}
    assert DescriptorIndex(8, kind="auto", size=AUTO_FLAT_MAX["single"] + 1).kind == "flat"
    assert DescriptorIndex(8, kind="auto", size=AUTO_FLAT_MAX["single"] + 1, arrival="single").kind == "pca-ivf"


def test_every_registered_index_kind_builds_its_faiss_index():
    built = {kind: DescriptorIndex(16, kind=kind, size=50_000) for kind in INDEX_KINDS}
    assert {kind: type(index.index) for kind, index in built.items()} == {
        "auto": faiss.IndexFlatIP, "flat": faiss.IndexFlatIP, "ivf": faiss.IndexIVFFlat,
        "ivf-pq": faiss.IndexRefineFlat, "hnsw": faiss.IndexHNSWFlat, "pca": faiss.IndexRefine,
        "pca-ivf": faiss.IndexRefine,
    }
    reduced = faiss.downcast_index(built["pca"].index.base_index)
    assert faiss.downcast_VectorTransform(reduced.chain.at(0)).d_out == 4 and built["pca"].index.k_factor == 8
    assert type(faiss.downcast_index(built["ivf-pq"].ivf)) is faiss.IndexIVFPQ and built["ivf-pq"].index.k_factor == 32
    assert built["ivf"].ivf.nprobe == 128 and built["hnsw"].index.hnsw.efSearch == 128
    fast_scan = faiss.downcast_index(built["pca-ivf"].ivf)
    assert type(fast_scan) is faiss.IndexIVFPQFastScan and (fast_scan.d, fast_scan.M, fast_scan.nbits) == (4, 4, 4)
    assert built["pca-ivf"].ivf.nprobe == min(PCA_IVF_PROBES, built["pca-ivf"].ivf.nlist) == 224
    assert built["pca-ivf"].settings.pca_ivf_shortlist == PCA_IVF_SHORTLIST
    with pytest.raises(ValueError, match="choose one of"):
        DescriptorIndex(16, kind="lsh")


def test_cli_says_which_index_auto_picked(query_db, caplog):
    root = query_db[0]
    caplog.set_level("INFO")
    assert main(["retrieve", "--query", str(root / "q.h5"), "--db", str(root / "db.h5"), "--index", "auto",
                 "--out", str(root / "p.txt")]) == 0
    assert "index flat (auto for 300 database images, queries in a batch)" in caplog.messages


def test_approximate_index_is_saved_and_reloaded_until_the_database_changes(tmp_path, rng, monkeypatch):
    db = clustered(rng, 3000, 32, clusters=30)
    write_globals(tmp_path / "db.h5", db, "db")
    write_globals(tmp_path / "q.h5", db[:20] + 0.1 * rng.normal(size=(20, 32)), "q")
    first = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "a.txt", index="ivf"))
    saved = list((tmp_path / "db.h5.index").glob("ivf-*.faiss"))
    assert len(saved) == 1

    def no_rebuild(*args, **kwargs):
        raise AssertionError("the saved index was rebuilt")

    with monkeypatch.context() as patch:
        patch.setattr(retrieve_module, "build_index", no_rebuild)
        again = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "b.txt", index="ivf"))
    assert again == first

    db[0] += 1.0  # other descriptors: another key, and the stale index is replaced
    (tmp_path / "db.h5").unlink()
    write_globals(tmp_path / "db.h5", db, "db")
    retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "c.txt", index="ivf")
    (replaced,) = (tmp_path / "db.h5.index").glob("ivf-*.faiss")
    assert replaced != saved[0]


@pytest.mark.parametrize("kind, damage", [
    ("ivf", lambda data: data[:200] + bytes(b ^ 0xFF for b in data[200:264]) + data[264:]),
    ("hnsw", lambda data: data[: len(data) // 2]),
    ("hnsw", lambda data: data[:100] + b"\0" * (len(data) - 100)),
])
def test_a_damaged_saved_index_is_rebuilt_not_used(tmp_path, rng, caplog, kind, damage):
    db = clustered(rng, 3000, 32, clusters=30)
    write_globals(tmp_path / "db.h5", db, "db")
    write_globals(tmp_path / "q.h5", db[:40] + 0.1 * rng.normal(size=(40, 32)), "q")
    first = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "a.txt", index=kind))
    (saved,) = (tmp_path / "db.h5.index").glob(f"{kind}-*.faiss")
    saved.write_bytes(damage(saved.read_bytes()))
    caplog.set_level("INFO")
    again = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "b.txt", index=kind))
    assert again == first
    assert any("rebuilding it" in message and str(saved) in message for message in caplog.messages)
    assert DescriptorIndex.load(saved, kind, saved.stem).kind == kind  # the rebuilt one verifies


def test_a_saved_index_of_another_database_is_not_used(tmp_path, rng):
    index = DescriptorIndex(8, kind="hnsw")
    index.add(rng.normal(size=(50, 8)))
    path = index.save(tmp_path / "hnsw-a.faiss", "hnsw-a")
    with pytest.raises(retrieve_module.SavedIndexError, match="another database"):
        DescriptorIndex.load(path, "hnsw", "hnsw-b")


def test_ivf_pq_on_a_small_database_is_one_line(query_db, capsys):
    root = query_db[0]
    status = main(["retrieve", "--query", str(root / "q.h5"), "--db", str(root / "q.h5"), "--index", "ivf-pq",
                   "--out", str(root / "p.txt")])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err and "needs at least" in err and "--index flat" in err
    assert not (root / "p.txt").exists()


@pytest.mark.parametrize("db_producer", ["head=supergf-sparse-xfeat", ""])
def test_descriptors_of_two_heads_are_not_ranked_against_each_other(tmp_path, rng, capsys, db_producer):
    for path, producer in ((tmp_path / "q.h5", "head=supergf-dense-xfeat"), (tmp_path / "db.h5", db_producer)):
        with H5Writer(path, producer=producer) as writer:
            for i in range(5):
                writer.add(f"{path.stem}/{i}.jpg", {"global_descriptor": rng.normal(size=16).astype(np.float32)})
    status = main(["pairs", "--from-retrieval", "--query", str(tmp_path / "q.h5"), "--db", str(tmp_path / "db.h5"),
                   "--out", str(tmp_path / "p.txt")])
    err = capsys.readouterr().err
    assert status == 2 and "made differently" in err and "supergf-dense-xfeat" in err and "Traceback" not in err
    assert not (tmp_path / "p.txt").exists()


def test_pca_ivf_finds_flats_first_answers_on_low_rank_descriptors(rng):
    reduced = DescriptorIndex(96, kind="pca-ivf", size=20_000, settings=IndexSettings(pca_ivf_probes=32))
    assert (reduced.ivf.nprobe, reduced.ivf.nlist) == (32, 141)  # a quarter of the lists searched
    _agrees_with_flat(rng, reduced)


def _saved_pca_ivf(tmp_path, rng, queries: int):
    """A pca-ivf index that `retrieve` built and saved beside a clustered database, and its pairs."""
    db = clustered(rng, 3000, 32, clusters=30)
    write_globals(tmp_path / "db.h5", db, "db")
    write_globals(tmp_path / "q.h5", db[:queries] + 0.1 * rng.normal(size=(queries, 32)), "q")
    first = read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "a.txt", index="pca-ivf"))
    (saved,) = (tmp_path / "db.h5.index").glob("pca-ivf-*.faiss")
    return saved, first


def test_pca_ivf_is_saved_loaded_and_checked(tmp_path, rng, caplog):
    saved, first = _saved_pca_ivf(tmp_path, rng, 40)
    loaded = DescriptorIndex.load(saved, "pca-ivf", saved.stem)
    assert loaded.ivf.nprobe == min(IndexSettings().pca_ivf_probes, loaded.ivf.nlist)
    assert loaded.settings.pca_ivf_shortlist == PCA_IVF_SHORTLIST
    saved.write_bytes(saved.read_bytes()[:-64])
    caplog.set_level("INFO")
    assert read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "b.txt", index="pca-ivf")) == first
    assert any("fails its checksum" in message and "rebuilding it" in message for message in caplog.messages)


def test_pca_ivf_reranks_its_shortlist_whatever_k(rng):
    """The shortlist is a number of candidates, not a multiple of k: one neighbour asked for is the
    first of five, and with a shortlist of the whole database every answer is flat's."""
    db = low_rank(rng, 5000, 64, rank=12)
    queries = db[:50] + 0.1 * rng.normal(size=(50, 64))
    exact = DescriptorIndex(64, kind="flat")
    reduced = DescriptorIndex(64, kind="pca-ivf", size=len(db), settings=IndexSettings(pca_ivf_probes=8))
    reduced.train(db)
    for index in (exact, reduced):
        index.add(db)
    assert (reduced.search(queries, 1)[1][:, 0] == reduced.search(queries, 5)[1][:, 0]).all()
    reduced.use_search_settings(IndexSettings(pca_ivf_probes=reduced.ivf.nlist, pca_ivf_shortlist=len(db)))
    truth_scores, truth = exact.search(queries, 5)
    scores, found = reduced.search(queries, 5)
    np.testing.assert_array_equal(found, truth)
    np.testing.assert_allclose(scores, truth_scores, atol=1e-5)


def test_a_saved_pca_ivf_of_the_older_layout_is_rebuilt(tmp_path, rng, caplog):
    saved, first = _saved_pca_ivf(tmp_path, rng, 20)
    record_path = saved.with_name(saved.name + ".json")
    record = json.loads(record_path.read_text())
    record_path.write_text(json.dumps({key: value for key, value in record.items() if key != "layout"}))
    with pytest.raises(retrieve_module.SavedIndexError, match="older layout"):
        DescriptorIndex.load(saved, "pca-ivf", saved.stem)
    caplog.set_level("INFO")
    assert read_pairs(retrieve(tmp_path / "q.h5", tmp_path / "db.h5", tmp_path / "b.txt", index="pca-ivf")) == first
    assert any("older layout" in message and "rebuilding it" in message for message in caplog.messages)
    assert json.loads(record_path.read_text())["layout"] == record["layout"]


def test_bf16_flat_gives_faiss_flats_answers(rng):
    db = l2_normalise(rng.normal(size=(20_000, 64)))  # random rows: many near-ties for bf16 to break
    queries = l2_normalise(db[:200] + 0.5 * rng.normal(size=(200, 64)))
    bf16, faiss_flat = Bf16FlatIndex(64), faiss.IndexFlatIP(64)
    for start in range(0, len(db), 3000):  # grows from no capacity
        bf16.add(db[start : start + 3000])
    faiss_flat.add(db)
    scores, ids = bf16.search(queries, 10)
    truth_scores, truth = faiss_flat.search(queries, 10)
    np.testing.assert_array_equal(ids, truth)
    np.testing.assert_allclose(scores, truth_scores, atol=1e-5)


def test_bf16_flat_pads_past_the_database_and_answers_an_empty_one(rng):
    index = Bf16FlatIndex(16, capacity=8)
    assert (index.search(l2_normalise(rng.normal(size=(2, 16))), 3)[1] == -1).all()
    index.add(l2_normalise(rng.normal(size=(5, 16))))
    scores, ids = index.search(l2_normalise(rng.normal(size=(3, 16))), 8)
    assert (np.sort(ids[:, :5], axis=1) == np.arange(5)).all() and (ids[:, 5:] == -1).all()
    assert np.isneginf(scores[:, 5:]).all() and (np.diff(scores[:, :5], axis=1) <= 0).all()


def test_flat_is_not_saved(tmp_path):
    with pytest.raises(SupergfError, match=r"flat\.faiss: index flat has nothing to build and is not saved"):
        DescriptorIndex(8).save(tmp_path / "flat.faiss", "flat")
    assert not (tmp_path / "flat.faiss").exists()


def test_flat_is_the_bf16_matmul_from_its_size_on_cpus_with_bf16_units(monkeypatch):
    from supergf.retrieval import index as index_module

    monkeypatch.setattr(index_module, "has_bf16_units", lambda device: True)
    assert isinstance(DescriptorIndex(8, kind="flat", size=BF16_FLAT_MIN).index, Bf16FlatIndex)
    assert isinstance(DescriptorIndex(8, kind="flat", size=BF16_FLAT_MIN - 1).index, faiss.IndexFlatIP)
    monkeypatch.setattr(index_module, "has_bf16_units", lambda device: False)
    assert isinstance(DescriptorIndex(8, kind="flat", size=10 * BF16_FLAT_MIN).index, faiss.IndexFlatIP)


def test_bad_index_settings_are_one_line_errors(query_db, capsys):
    from supergf.pipeline.config import RetrievalSettings, RunConfigError

    with pytest.raises(RunConfigError, match=r"^retrieval.probes must be at least 1, got 0; fix --probes$"):
        RetrievalSettings(probes=0)
    with pytest.raises(SupergfError, match="re-ranks at least 1 candidate, not 0"):
        IndexSettings(pca_ivf_shortlist=0)
    with pytest.raises(ValueError, match=r"unknown query arrival 'stream'; choose one of \['batch', 'single'\]"):
        auto_kind(1000, "stream")
    root = query_db[0]
    status = main(["retrieve", "--query", str(root / "q.h5"), "--db", str(root / "db.h5"), "--index", "pca-ivf",
                   "--probes", "0", "--out", str(root / "p.txt")])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err and "at least 1 inverted list" in err and "--probes" in err
