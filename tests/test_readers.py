"""Dataset readers: tiny datasets written here in each format's documented on-disk layout, plus our
real Strecha and corridor sets."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from supergf.data.readers import DatasetFormatError, detect_format, fov_overlap_labels, open_dataset
from supergf.data.readers.msls import read_msls
from supergf.data.readers.sfm_text import read_nvm_poses
from supergf.data.readers.strecha import read_strecha_camera
from supergf.geometry import camera_center, qvec_to_rotmat, rotmat_to_qvec
from supergf.io.text import Camera, write_cameras


def touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def write_lines(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines))
    return path


# --- generic geometry of the ground truth ------------------------------------------------------


def test_fov_overlap_is_one_for_identical_views_and_zero_when_apart_or_opposed():
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [500.0, 0.0], [0.0, -30.0]])
    headings = np.array([0.0, 180.0, 45.0, 0.0, 0.0])
    labels = fov_overlap_labels(positions[:1], headings[:1], positions, headings).toarray()[0]
    assert labels.shape == (5,) and labels.dtype == np.float32
    assert labels[0] == pytest.approx(1.0)
    assert labels[1] == 0.0 and labels[3] == 0.0  # opposite heading; far away
    assert labels[2] == pytest.approx(0.5, abs=0.07)  # same apex, turned by half the 90 degree FoV
    assert 0.0 < labels[4] < 1.0  # 30 m behind, same heading: sees part of the same ground
    assert ((labels >= 0) & (labels <= 1)).all()


def test_fov_overlap_is_symmetric_and_decreases_with_distance():
    rng = np.random.default_rng(1)
    positions, headings = rng.uniform(0, 80, (30, 2)), rng.uniform(0, 360, 30)
    labels = fov_overlap_labels(positions, headings, positions, headings, samples=24).toarray()
    assert np.abs(labels - labels.T).max() < 0.1
    behind = np.stack([np.zeros(6), -np.array([0.0, 10, 20, 40, 60, 90])], axis=1)
    along = fov_overlap_labels(np.zeros((1, 2)), np.zeros(1), behind, np.zeros(6)).toarray()[0]
    assert (np.diff(along) <= 0).all() and along[0] == pytest.approx(1.0) and along[-1] < 0.2


def test_fov_overlap_of_empty_sets_and_mismatched_headings():
    assert fov_overlap_labels(np.zeros((0, 2)), np.zeros(0), np.zeros((3, 2)), np.zeros(3)).shape == (0, 3)
    with pytest.raises(ValueError, match="3 database positions but 1 / 2 headings"):
        fov_overlap_labels(np.zeros((1, 2)), np.zeros(1), np.zeros((3, 2)), np.zeros(2))


# --- VPR folder layout (VPR-methods-evaluation) --------------------------------------------------


def vpr_name(east: float, north: float, heading: float | None = None) -> str:
    if heading is None:
        return f"@{east:.2f}@{north:.2f}@17@T@40.44@-79.99@@@@@@@@@.jpg"
    return f"@{east:.2f}@{north:.2f}@17@T@40.44@-79.99@pano@0@{heading:g}@0@0@@@@.jpg"


def test_vpr_folder_positions_headings_and_25m_positives(tmp_path):
    for i, east in enumerate([0.0, 10.0, 31.0, 100.0]):
        touch(tmp_path / "database" / f"{i}" / vpr_name(500000 + east, 4400000.0, heading=90.0))
    touch(tmp_path / "queries" / vpr_name(500005.0, 4400000.0, heading=90.0))
    touch(tmp_path / "queries" / vpr_name(500300.0, 4400000.0, heading=90.0))
    assert detect_format(tmp_path) == "vpr-folder"
    dataset = open_dataset(tmp_path)
    assert len(dataset.database) == 4 and len(dataset.queries) == 2
    assert dataset.database[1].position == pytest.approx([500010.0, 4400000.0])
    assert dataset.database[1].heading == 90.0
    assert dataset.database[1].name.startswith("database/1/@")
    assert dataset.positives(0).tolist() == [0, 1]  # 5 m and 5 m away; 26 m and 95 m are not
    assert dataset.positives(0, dist=26.0).tolist() == [0, 1, 2]  # the radius is inclusive
    assert dataset.all_positives()[1].size == 0
    labels = dataset.soft_labels()
    assert labels.shape == (2, 4) and labels[0, 0] > 0.8 and labels[1].nnz == 0


def test_vpr_folder_without_headings_has_positives_but_no_soft_labels(tmp_path):
    touch(tmp_path / "database" / vpr_name(0.0, 0.0))
    touch(tmp_path / "queries" / vpr_name(3.0, 4.0))
    dataset = open_dataset(tmp_path, format="vpr-folder")
    assert dataset.queries[0].heading is None
    assert dataset.positives(0, dist=5.0).tolist() == [0]
    assert dataset.positives(0, dist=4.9).size == 0
    with pytest.raises(DatasetFormatError, match="heading"):
        dataset.soft_labels()
    with pytest.raises(IndexError):
        dataset.positives(1)


def test_vpr_folder_image_list_file_and_bad_names(tmp_path):
    touch(tmp_path / "database" / vpr_name(0.0, 0.0))
    touch(tmp_path / "database" / vpr_name(1000.0, 0.0))
    write_lines(tmp_path / "database_images_paths.txt", [vpr_name(0.0, 0.0)])
    touch(tmp_path / "queries" / "holiday.jpg")
    with pytest.raises(DatasetFormatError, match=r"holiday\.jpg.*@UTM_east@UTM_north@"):
        open_dataset(tmp_path, format="vpr-folder")
    (tmp_path / "queries" / "holiday.jpg").rename(tmp_path / "queries" / vpr_name(1.0, 1.0))
    dataset = open_dataset(tmp_path, format="vpr-folder")
    assert len(dataset.database) == 1  # the list file wins over the folder scan


def test_missing_folder_names_the_folder(tmp_path):
    touch(tmp_path / "database" / vpr_name(0.0, 0.0))
    with pytest.raises(DatasetFormatError, match=r"queries: missing folder"):
        open_dataset(tmp_path, format="vpr-folder")
    with pytest.raises(DatasetFormatError, match="not a known dataset layout"):
        open_dataset(tmp_path)
    with pytest.raises(DatasetFormatError, match="missing folder"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetFormatError, match="unknown dataset format"):
        open_dataset(tmp_path, format="kitti")


# --- MSLS ----------------------------------------------------------------------------------------


def write_msls_side(folder: Path, rows: list[dict], *, geo: bool = True) -> None:
    """One city's query/ or database/ folder with the official csv headers."""
    write_lines(
        folder / "seq_info.csv",
        [",key,sequence_key,frame_number"] + [f"{i},{r['key']},{r['seq']},{i}" for i, r in enumerate(rows)],
    )
    write_lines(
        folder / "subtask_index.csv",
        [",key,all,s2w,w2s,o2n,n2o,d2n,n2d"]
        + [f"{i},{r['key']},True,False,False,False,False,{r['night']},False" for i, r in enumerate(rows)],
    )
    if geo:
        write_lines(
            folder / "postprocessed.csv",
            [",key,easting,northing,unique_cluster,control_panel,night,view_direction"]
            + [f"{i},{r['key']},{r['e']},{r['n']},0,False,{r['night']},{r['view']}" for i, r in enumerate(rows)],
        )
        write_lines(
            folder / "raw.csv",
            [",key,lon,lat,ca,captured_at,pano"]
            + [f"{i},{r['key']},12.5,55.6,{r['ca']},1500000000000,{r['pano']}" for i, r in enumerate(rows)],
        )
    for r in rows:
        touch(folder / "images" / f"{r['key']}.jpg")


def msls_row(key: str, east: float, north: float, ca: float, *, night=False, pano=False, view="Forward") -> dict:
    seq = "s" + key[0]
    return {"key": key, "seq": seq, "e": east, "n": north, "ca": ca, "night": night, "pano": pano, "view": view}


@pytest.fixture
def msls_root(tmp_path) -> Path:
    city = tmp_path / "train_val" / "cph"
    write_msls_side(
        city / "database",
        [
            msls_row("d0", 350000.0, 6170000.0, 0.0),
            msls_row("d1", 350020.0, 6170000.0, 0.0),
            msls_row("d2", 350000.0, 6170000.0, 180.0, pano=True),
            msls_row("d3", 351000.0, 6170000.0, 0.0),
        ],
    )
    write_msls_side(
        city / "query",
        [
            msls_row("q0", 350001.0, 6170000.0, 10.0, night=True),
            msls_row("q1", 350990.0, 6170000.0, 0.0, view="Sideways"),
        ],
    )
    write_msls_side(tmp_path / "test" / "miami" / "query", [msls_row("t0", 0, 0, 0)], geo=False)
    write_msls_side(tmp_path / "test" / "miami" / "database", [msls_row("t1", 0, 0, 0)], geo=False)
    return tmp_path


def test_msls_positions_headings_flags_and_positives(msls_root):
    assert detect_format(msls_root) == "msls"
    dataset = open_dataset(msls_root, cities="val")  # sf is absent: only the present val city is read
    assert [d.name for d in dataset.database][0] == "train_val/cph/database/images/d0.jpg"
    q0, q1 = dataset.queries
    assert q0.position == pytest.approx([350001.0, 6170000.0]) and q0.heading == 10.0
    assert q0.flags["night"] is True and q1.flags["night"] is False
    assert q1.flags["view"] == "Sideways" and q0.flags["city"] == "cph"
    assert "d2n" in q0.flags["subtasks"] and "d2n" not in q1.flags["subtasks"]
    assert dataset.database[2].flags["panorama"] is True
    assert dataset.positives(0).tolist() == [0, 1, 2]  # 1, 19 and 1 m away
    assert dataset.positives(1).tolist() == [3]
    assert dataset.positives(0, dist=10.0).tolist() == [0, 2]


def test_msls_exclude_panoramas_and_derived_soft_labels(msls_root):
    dataset = read_msls(msls_root, cities=["cph"], exclude_panoramas=True)
    assert [d.name.split("/")[-1] for d in dataset.database] == ["d0.jpg", "d1.jpg", "d3.jpg"]
    labels = dataset.soft_labels().toarray()
    assert labels.shape == (2, 3) and labels.dtype == np.float32
    assert labels[0, 0] > 0.8 and 0.0 < labels[0, 1] < labels[0, 0] and labels[0, 2] == 0.0
    assert labels[1, 2] > 0.5 and ((labels >= 0) & (labels <= 1)).all()


def test_msls_gcl_label_file_is_used_and_sliced_like_the_items(msls_root):
    fov = np.array([[0.9, 0.4, 0.7, 0.0], [0.0, 0.0, 0.0, 0.6]], dtype=np.float32)
    with h5py.File(msls_root / "train_val" / "cph_gt.h5", "w") as f:
        f["fov"] = fov
    assert np.allclose(read_msls(msls_root, cities=["cph"]).soft_labels().toarray(), fov)
    sliced = read_msls(msls_root, cities=["cph"], exclude_panoramas=True).soft_labels().toarray()
    assert np.allclose(sliced, fov[:, [0, 1, 3]])


def test_msls_gcl_labels_of_two_cities_are_block_diagonal(msls_root):
    sf = msls_root / "train_val" / "sf"
    write_msls_side(sf / "database", [msls_row("e0", 550000.0, 4180000.0, 0.0)])
    write_msls_side(sf / "query", [msls_row("r0", 550000.0, 4180000.0, 0.0)])
    with h5py.File(msls_root / "train_val" / "cph_gt.h5", "w") as f:
        f["fov"] = np.full((2, 4), 0.25, dtype=np.float32)
    with h5py.File(msls_root / "train_val" / "sf_gt.h5", "w") as f:
        f["fov"] = np.array([[0.75]], dtype=np.float32)
    dataset = read_msls(msls_root, cities="val")
    labels = dataset.soft_labels().toarray()
    assert [q.flags["city"] for q in dataset.queries] == ["cph", "cph", "sf"]
    assert labels.shape == (3, 5)
    assert np.allclose(labels[:2, :4], 0.25) and labels[2, 4] == 0.75
    assert labels[:2, 4].sum() == 0 and labels[2, :4].sum() == 0


def test_msls_gcl_label_file_of_the_wrong_shape_or_missing(msls_root, tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    with h5py.File(labels / "cph_gt.h5", "w") as f:
        f["fov"] = np.zeros((3, 4), dtype=np.float32)
    with pytest.raises(DatasetFormatError, match=r"cph_gt\.h5.*shape \(3, 4\).*2 queries and 4"):
        read_msls(msls_root, cities=["cph"], gcl_labels=labels).soft_labels()
    (labels / "cph_gt.h5").unlink()
    with pytest.raises(DatasetFormatError, match=r"cph_gt\.h5: missing GCL label file"):
        read_msls(msls_root, cities=["cph"], gcl_labels=labels)


def test_msls_test_city_has_images_but_no_ground_truth(msls_root):
    dataset = read_msls(msls_root, cities="test")
    assert len(dataset.queries) == 1 and dataset.queries[0].position is None
    with pytest.raises(DatasetFormatError, match="MSLS server"):
        dataset.positives(0)


def test_msls_csv_without_a_required_column_names_file_and_column(msls_root):
    post = msls_root / "train_val" / "cph" / "query" / "postprocessed.csv"
    lines = post.read_text().splitlines()
    post.write_text("\n".join(line.rsplit(",", 1)[0] for line in lines) + "\n")  # drop view_direction
    with pytest.raises(DatasetFormatError, match=r"query/postprocessed\.csv: missing column\(s\) view_direction"):
        read_msls(msls_root, cities=["cph"])


def test_msls_csv_keys_out_of_order_or_bad_booleans(msls_root):
    raw = msls_root / "train_val" / "cph" / "database" / "raw.csv"
    header, *rows = raw.read_text().splitlines()
    raw.write_text("\n".join([header, rows[1], rows[0], *rows[2:]]) + "\n")
    with pytest.raises(DatasetFormatError, match=r"database/raw\.csv: its keys differ from seq_info\.csv"):
        read_msls(msls_root, cities=["cph"])
    raw.write_text("\n".join([header, *rows]).replace(",False", ",maybe") + "\n")
    with pytest.raises(DatasetFormatError, match=r"raw\.csv: column pano must hold True/False, got 'maybe'"):
        read_msls(msls_root, cities=["cph"])


def test_msls_missing_city_names_the_expected_folder(msls_root):
    with pytest.raises(DatasetFormatError, match=r"train_val/london: missing folder"):
        read_msls(msls_root, cities=["london"])
    with pytest.raises(DatasetFormatError, match="none of the MSLS train cities"):
        read_msls(msls_root, cities="train")


# --- Pitts30k and Tokyo 24/7 (.mat dbStruct) ------------------------------------------------------


def cell(names: list[str]) -> np.ndarray:
    array = np.empty((len(names), 1), dtype=object)
    array[:, 0] = names
    return array


def write_dbstruct(path: Path, db_names, utm_db, q_names, utm_q, *, compress: bool = False, **extra) -> None:
    struct = {
        "whichSet": "test",
        "dbImageFns": cell(db_names),
        "utmDb": np.asarray(utm_db, dtype=np.float64).T,
        "qImageFns": cell(q_names),
        "utmQ": np.asarray(utm_q, dtype=np.float64).T,
        "numImages": len(db_names),
        "numQueries": len(q_names),
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
        **extra,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(path, {"dbStruct": struct}, do_compression=compress)


@pytest.mark.parametrize("compress", [False, True])
def test_pitts30k_dbstruct_pytorch_layout(tmp_path, compress):
    db_names = ["000/000000_pitch1_yaw1.jpg", "000/000000_pitch1_yaw2.jpg", "001/001000_pitch1_yaw1.jpg"]
    q_names = ["000/000001_pitch1_yaw1.jpg"]
    write_dbstruct(
        tmp_path / "datasets" / "pitts30k_test.mat",
        db_names,
        [[584000.0, 4477000.0], [584000.0, 4477000.0], [584100.0, 4477000.0]],
        q_names,
        [[584010.0, 4477000.0]],
        compress=compress,
    )
    for name in db_names:
        touch(tmp_path / name)
    touch(tmp_path / "queries_real" / q_names[0])
    assert detect_format(tmp_path) == "pitts30k"
    dataset = open_dataset(tmp_path)
    assert dataset.format == "pitts30k" and len(dataset.database) == 3
    assert dataset.queries[0].name == "queries_real/000/000001_pitch1_yaw1.jpg"
    assert dataset.queries[0].path.is_file()
    assert dataset.database[2].position == pytest.approx([584100.0, 4477000.0])
    assert dataset.positives(0).tolist() == [0, 1]
    assert dataset.positives(0, dist=100.0).tolist() == [0, 1, 2]


def test_pitts_matlab_layout_and_own_radius(tmp_path):
    write_dbstruct(tmp_path / "pitts30k_val.mat", ["a.jpg"], [[0.0, 0.0]], ["b.jpg"], [[30.0, 0.0]])
    touch(tmp_path / "images" / "a.jpg")
    touch(tmp_path / "queries" / "b.jpg")
    dataset = open_dataset(tmp_path, format="pitts30k", split="val", positive_dist=40.0)
    assert dataset.database[0].name == "images/a.jpg" and dataset.queries[0].name == "queries/b.jpg"
    assert dataset.positives(0).tolist() == [0]


def test_tokyo247_dbstruct_with_timestamps(tmp_path):
    write_dbstruct(
        tmp_path / "tokyo247.mat",
        ["03814/381400_000.png", "03814/381400_012.png"],
        [[380000.0, 3950000.0], [380500.0, 3950000.0]],
        ["247query/00001.jpg"],
        [[380003.0, 3950004.0]],
        dbTimeStamp=np.array([201001.0, 201002.0]),
        qTimeStamp=np.array([201412.0]),
    )
    touch(tmp_path / "images" / "03814" / "381400_000.png")
    touch(tmp_path / "query" / "247query" / "00001.jpg")
    assert detect_format(tmp_path) == "tokyo247"
    dataset = open_dataset(tmp_path)
    assert dataset.database[1].flags["timestamp"] == 201002.0
    assert dataset.database[1].flags["panorama_index"] == 0  # 12 cutouts per panorama
    assert dataset.queries[0].flags["timestamp"] == 201412.0
    assert dataset.positives(0).tolist() == [0]


def test_mat_without_dbstruct_or_fields_or_images(tmp_path):
    scipy.io.savemat(tmp_path / "tokyo247.mat", {"something": np.zeros(3)})
    with pytest.raises(DatasetFormatError, match=r"tokyo247\.mat: no struct 'dbStruct'; found variables \['something'"):
        open_dataset(tmp_path, format="tokyo247")
    scipy.io.savemat(tmp_path / "tokyo247.mat", {"dbStruct": {"dbImageFns": cell(["a.jpg"])}})
    with pytest.raises(DatasetFormatError, match="dbStruct lacks field"):
        open_dataset(tmp_path, format="tokyo247")
    write_dbstruct(tmp_path / "tokyo247.mat", ["a.jpg"], [[0.0, 0.0]], ["b.jpg"], [[0.0, 0.0]])
    with pytest.raises(DatasetFormatError, match="first database image 'a.jpg' is not in any of"):
        open_dataset(tmp_path, format="tokyo247")
    (tmp_path / "tokyo247.mat").write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(DatasetFormatError, match=r"tokyo247\.mat"):
        open_dataset(tmp_path, format="tokyo247")
    with pytest.raises(DatasetFormatError, match=r"pitts30k_test\.mat: missing file"):
        open_dataset(tmp_path, format="pitts30k")


# --- Nordland --------------------------------------------------------------------------------------


def test_nordland_frame_index_tolerance(tmp_path):
    for i in range(1, 31):
        touch(tmp_path / "summer" / f"{i}.png")  # natural order: 2 before 10
        touch(tmp_path / "winter" / f"{i}.png")
    assert detect_format(tmp_path) == "nordland"
    dataset = open_dataset(tmp_path)
    assert dataset.queries[9].name == "winter/10.png" and dataset.database[9].flags["frame"] == 9
    assert dataset.positives(15).tolist() == list(range(5, 26))
    assert dataset.positives(0, dist=2).tolist() == [0, 1, 2]
    assert dataset.positives(29, dist=0).tolist() == [29]


def test_nordland_seasons_must_be_frame_aligned(tmp_path):
    touch(tmp_path / "summer" / "1.png")
    touch(tmp_path / "summer" / "2.png")
    touch(tmp_path / "spring" / "1.png")
    with pytest.raises(DatasetFormatError, match="summer/ has 2 frames but spring/ has 1"):
        open_dataset(tmp_path, format="nordland", query_folder="spring")


# --- VPR-Bench layout: our real corridor set ---------------------------------------------------------


def test_corridor_real_ground_truth_is_index_plus_minus_two(corridor_dir):
    assert detect_format(corridor_dir) == "vpr-bench"
    dataset = open_dataset(corridor_dir)
    assert len(dataset.queries) == len(dataset.database) == 111
    assert dataset.queries[5].name == "query/0000005.jpg" and dataset.queries[5].path.is_file()
    for i, positives in enumerate(dataset.all_positives()):
        assert positives.tolist() == list(range(max(0, i - 2), min(110, i + 2) + 1))
    with pytest.raises(ValueError, match="fixed lists"):
        dataset.positives(0, dist=3)
    labels = dataset.soft_labels()  # what training reads: 1 for a listed positive, 0 elsewhere
    assert labels.shape == (111, 111) and labels.nnz == sum(len(p) for p in dataset.all_positives())
    assert labels[5].toarray().ravel().nonzero()[0].tolist() == [3, 4, 5, 6, 7] and labels.max() == 1.0


def test_vpr_bench_npy_matches_csv(corridor_dir, tmp_path):
    root = tmp_path / "corridor"
    for folder in ("query", "ref"):
        (root / folder).mkdir(parents=True)
        for image in sorted((corridor_dir / folder).iterdir()):
            (root / folder / image.name).symlink_to(image)
    (root / "ground_truth_new.npy").symlink_to(corridor_dir / "ground_truth_new.npy")
    from_npy = open_dataset(root, format="vpr-bench").all_positives()
    from_csv = open_dataset(corridor_dir, format="vpr-bench").all_positives()
    assert all(np.array_equal(a, b) for a, b in zip(from_npy, from_csv, strict=True))


def test_vpr_bench_bad_ground_truth(tmp_path):
    touch(tmp_path / "query" / "0.jpg")
    touch(tmp_path / "ref" / "0.jpg")
    with pytest.raises(DatasetFormatError, match="no ground truth; expected ground_truth.csv"):
        open_dataset(tmp_path)
    write_lines(tmp_path / "ground_truth.csv", ["query_index,query_file,positive_ref_indices", "0,query/0.jpg,0 4"])
    with pytest.raises(DatasetFormatError, match=r"ground_truth\.csv: query 0 lists ref indices outside \[0, 1\)"):
        open_dataset(tmp_path)
    write_lines(tmp_path / "ground_truth.csv", ["query_index,query_file,positive_ref_indices", "0,query/7.jpg,0"])
    with pytest.raises(DatasetFormatError, match=r"lists query/7\.jpg where the images sort as query/0\.jpg"):
        open_dataset(tmp_path)
    write_lines(tmp_path / "ground_truth.csv", ["query_index,positives", "0,0"])
    with pytest.raises(DatasetFormatError, match=r"missing column\(s\) positive_ref_indices"):
        open_dataset(tmp_path)


# --- Strecha (real files) -------------------------------------------------------------------------------


def test_strecha_real_cameras_are_world_to_camera(strecha_dir):
    assert detect_format(strecha_dir) == "strecha"
    dataset = open_dataset(strecha_dir, queries=["0003.jpg", "0007.jpg"])
    assert len(dataset.database) == 9 and [q.name for q in dataset.queries] == ["0003.jpg", "0007.jpg"]
    K_txt = np.loadtxt(strecha_dir / "images" / "K.txt")
    K_colmap = K_txt + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])  # pixel centres at half-integers
    items = dataset.database + dataset.queries
    for item in items:
        assert np.allclose(item.camera.K(), K_colmap) and (item.camera.width, item.camera.height) == (3072, 2048)
        R, t = item.pose
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
    raw = np.loadtxt(strecha_dir / "gt_dense_cameras" / "0000.jpg.camera", skiprows=7, max_rows=1)
    assert camera_center(*dataset.database[0].pose) == pytest.approx(raw, abs=1e-4)  # R has 6 digits
    # All optical axes (third row of R_cw, in world coordinates) converge on the fountain.
    centres = np.array([camera_center(*i.pose) for i in items])
    axes = np.array([i.pose[0][2] for i in items])
    projector = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    target = np.linalg.solve(projector.sum(0), np.einsum("nij,nj->i", projector, centres))
    to_target = (target - centres) / np.linalg.norm(target - centres, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((to_target * axes).sum(1), -1, 1))).max() < 5.0
    positives = dataset.positives(0)
    assert positives.size and (np.linalg.norm(centres[positives] - centres[9], axis=1) <= 5.0).all()


def test_strecha_without_queries_and_ground_truth_of_mismatched_dimensions(strecha_dir):
    dataset = open_dataset(strecha_dir)
    assert len(dataset.database) == 11 and dataset.queries == [] and dataset.all_positives() == []
    from supergf.data.readers.base import RadiusGroundTruth

    with pytest.raises(ValueError, match="3-D, queries 2-D"):
        RadiusGroundTruth(np.zeros((4, 3)), np.zeros((2, 2)), default_dist=1.0, unit="m")


def test_strecha_camera_parser_is_the_one_of_the_pose_evaluation(strecha_dir):
    from supergf.eval.localization import read_strecha_cameras

    cameras, poses = read_strecha_cameras(strecha_dir / "gt_dense_cameras", ["0000.jpg"], max_side=1024)
    item = open_dataset(strecha_dir).database[0]
    assert item.name == "0000.jpg" and np.allclose(poses["0000.jpg"][0], item.pose[0])
    assert (cameras["0000.jpg"].width, cameras["0000.jpg"].height) == (1024, 683)
    assert np.allclose(cameras["0000.jpg"].params * 3, item.camera.params, rtol=2e-3)


def test_strecha_bad_camera_file_and_unknown_query(tmp_path, strecha_dir):
    bad = write_lines(tmp_path / "0000.jpg.camera", ["1 0 0", "0 1 0", "0 0 1"])
    with pytest.raises(DatasetFormatError, match=r"0000\.jpg\.camera: 9 numbers; expected 26"):
        read_strecha_camera(bad)
    with pytest.raises(DatasetFormatError, match="no image '9999.jpg'"):
        open_dataset(strecha_dir, format="strecha", queries=["9999.jpg"])


# --- RobotCar Seasons -------------------------------------------------------------------------------------


def nvm_line(name: str, R: np.ndarray, centre: np.ndarray, focal: float = 400.0) -> str:
    q = rotmat_to_qvec(R)
    return " ".join([name, f"{focal}", *(f"{v:.12g}" for v in q), *(f"{v:.12g}" for v in centre), "0", "0"])


@pytest.fixture
def robotcar_root(tmp_path) -> Path:
    for side, fx in (("left", 400.0), ("rear", 401.0), ("right", 402.0)):
        lines = [f"fx {fx}", f"fy {fx}", "cx 508.2", "cy 498.9"]
        write_lines(tmp_path / "intrinsics" / f"{side}_intrinsics.txt", lines)
    names = ["overcast-reference/rear/1417176458999821.png", "overcast-reference/left/1417176459999821.png"]
    for name in names:
        touch(tmp_path / "images" / Path(name).with_suffix(".jpg"))
    R = qvec_to_rotmat(np.array([0.9, 0.1, -0.3, 0.2]))
    cameras = [nvm_line(names[0], R, np.array([1.0, 2.0, 3.0])), nvm_line(names[1], np.eye(3), np.zeros(3))]
    write_lines(tmp_path / "3D-models" / "all-merged" / "all.nvm", ["NVM_V3", "", "2", *cameras, "", "0", "", "0"])
    for condition in ("night", "dusk"):
        for side in ("left", "rear"):
            touch(tmp_path / "images" / condition / side / "1418235223450115.jpg")
    per_location = tmp_path / "3D-models" / "individual" / "queries_per_location"
    write_lines(per_location / "queries_location_007.txt", ["night/rear/1418235223450115.jpg"])
    return tmp_path


def test_robotcar_database_poses_from_nvm_and_queries_with_intrinsics(robotcar_root):
    assert detect_format(robotcar_root) == "robotcar-seasons"
    dataset = open_dataset(robotcar_root)
    assert dataset.image_dir == robotcar_root / "images"
    names = [d.name for d in dataset.database]
    assert names == ["overcast-reference/left/1417176459999821.jpg", "overcast-reference/rear/1417176458999821.jpg"]
    rear = dataset.database[1]
    R, t = rear.pose
    assert np.allclose(R, qvec_to_rotmat(np.array([0.9, 0.1, -0.3, 0.2])))
    assert camera_center(R, t) == pytest.approx([1.0, 2.0, 3.0])
    assert rear.camera.model == "PINHOLE" and rear.camera.params.tolist() == [401.0, 401.0, 508.2, 498.9]
    assert rear.flags == {"condition": "overcast-reference", "camera": "rear", "timestamp": 1417176458999821}
    assert len(dataset.queries) == 4 and {q.flags["condition"] for q in dataset.queries} == {"night", "dusk"}
    assert all(q.pose is None and q.camera.width == 1024 for q in dataset.queries)
    located = [q for q in dataset.queries if "location" in q.flags]
    assert [(q.name, q.flags["location"]) for q in located] == [("night/rear/1418235223450115.jpg", 7)]
    with pytest.raises(DatasetFormatError, match="visuallocalization.net"):
        dataset.positives(0)


def test_robotcar_query_list_with_intrinsics_and_colmap_text_model(robotcar_root, tmp_path):
    query_list = write_cameras(
        tmp_path / "night_queries_with_intrinsics.txt",
        {"night/rear/1418235223450115.jpg": Camera("SIMPLE_RADIAL", 1024, 1024, np.array([400.0, 512, 512, 0.0]))},
    )
    model = tmp_path / "model"
    write_lines(model / "cameras.txt", ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS", "1 PINHOLE 1024 1024 400 400 512 512"])
    write_lines(
        model / "images.txt",
        ["# two lines per image", "1 1 0 0 0 0.5 0 0 1 overcast-reference/rear/1417176458999821.jpg", ""],
    )
    dataset = open_dataset(robotcar_root, reference_model=model, query_lists=[query_list])
    assert [q.name for q in dataset.queries] == ["night/rear/1418235223450115.jpg"]
    assert dataset.queries[0].camera.model == "SIMPLE_RADIAL"
    assert len(dataset.database) == 1 and dataset.database[0].pose[1] == pytest.approx([0.5, 0.0, 0.0])


def test_robotcar_bad_inputs(robotcar_root):
    (robotcar_root / "intrinsics" / "left_intrinsics.txt").write_text("fx 400\nfy 400\n")
    with pytest.raises(DatasetFormatError, match=r"left_intrinsics\.txt: missing cx, cy"):
        open_dataset(robotcar_root, format="robotcar-seasons")
    bad_nvm = write_lines(robotcar_root / "bad.nvm", ["NVM_V3", "2", "a.png 400 1 0 0 0 0 0 0 0 0"])
    with pytest.raises(DatasetFormatError, match=r"bad\.nvm: expected 2 camera lines"):
        read_nvm_poses(bad_nvm)
