"""Training views of real photographs: exact ground truth, determinism, reuse, the CLI."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from supergf.cli.main import main
from supergf.data.readers import open_dataset
from supergf.data.synthetic.photo_views import (
    CONDITIONS,
    PhotoViewsError,
    list_photos,
    perspective_view,
    random_appearance,
    render_photo_views,
)
from supergf.io.images import read_image


@pytest.fixture
def photo_dir(tmp_path, textures_dir):
    folder = tmp_path / "photos"
    folder.mkdir()
    for path in sorted((textures_dir / "facade").glob("*.jpg"))[:3]:
        shutil.copy2(path, folder / path.name)
    (folder / "ignored.mask.png").write_bytes(b"")
    return folder


def test_each_query_lists_its_own_photographs_views(photo_dir, tmp_path):
    root = render_photo_views(list_photos([photo_dir]), tmp_path / "views", db_views=2, query_views=5,
                              size=(96, 72), thumbnail_share=0.0)
    dataset = open_dataset(root, "vpr-bench")
    assert len(dataset.database) == 6 and len(dataset.queries) == 15
    assert [list(p) for p in dataset.all_positives()] == [[2 * (q // 5), 2 * (q // 5) + 1] for q in range(15)]
    labels = dataset.soft_labels().toarray()
    assert labels.shape == (15, 6) and labels.sum() == 30 and set(np.unique(labels)) == {0.0, 1.0}
    assert all(read_image(item.path).shape == (72, 96, 3) for item in dataset.database + dataset.queries)


def test_views_are_deterministic_and_a_finished_folder_is_reused(photo_dir, tmp_path):
    photos = list_photos([photo_dir])
    first = render_photo_views(photos, tmp_path / "a", query_views=2, size=(64, 48))
    second = render_photo_views(photos, tmp_path / "b", query_views=2, size=(64, 48))
    names = sorted(p.relative_to(first) for p in first.rglob("*.jpg"))
    assert names == sorted(p.relative_to(second) for p in second.rglob("*.jpg"))
    assert all((first / n).read_bytes() == (second / n).read_bytes() for n in names)
    stamp = (first / "ground_truth.csv").stat().st_mtime_ns
    assert render_photo_views(photos, first, query_views=2, size=(64, 48)) == first
    assert (first / "ground_truth.csv").stat().st_mtime_ns == stamp
    with pytest.raises(PhotoViewsError, match="--overwrite"):
        render_photo_views(photos, first, query_views=3, size=(64, 48))
    render_photo_views(photos, first, query_views=3, size=(64, 48), overwrite=True)
    assert len(list((first / "query").glob("*.jpg"))) == 9


def test_thumbnails_keep_the_aspect_at_64_to_96_pixels(photo_dir, tmp_path):
    root = render_photo_views(list_photos([photo_dir]), tmp_path / "views", query_views=2, thumbnail_share=1.0)
    sizes = [read_image(p).shape[:2] for p in sorted((root / "query").glob("*.jpg"))]
    assert all(64 <= max(h, w) < 96 and abs(w / h - 4 / 3) < 0.05 for h, w in sizes)


def test_night_is_darker_than_day_and_a_view_keeps_the_photos_layout():
    photo = np.zeros((120, 160, 3), dtype=np.uint8)
    photo[:, :80] = 230  # left half bright
    view = perspective_view(photo, np.random.default_rng(0), (80, 60), jitter=0.02)
    assert view[:, :30].mean() > 180 and view[:, 50:].mean() < 60
    means = {c: np.mean([random_appearance(photo, np.random.default_rng(s), c).mean() for s in range(8)])
             for c in CONDITIONS}
    assert means["night"] < means["dusk"] < means["day"]


def test_no_photographs_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(PhotoViewsError, match="no photographs"):
        list_photos([tmp_path / "empty"])
    with pytest.raises(PhotoViewsError, match="not a folder"):
        list_photos([tmp_path / "missing"])


def test_cli_writes_a_dataset_the_trainer_reads(photo_dir, tmp_path, capsys):
    assert main(["synth-views", "--photos", str(photo_dir), "--out", str(tmp_path / "v"), "--query-views", "2"]) == 0
    assert "3 photographs" in capsys.readouterr().out
    assert len(open_dataset(tmp_path / "v", "vpr-bench").queries) == 6
    assert main(["synth-views", "--photos", str(tmp_path / "nowhere"), "--out", str(tmp_path / "w")]) == 2


def test_cli_writes_views_at_the_size_asked(photo_dir, tmp_path):
    assert main(["synth-views", "--photos", str(photo_dir), "--out", str(tmp_path / "v"), "--query-views", "0",
                 "--size", "64x48"]) == 0
    refs = sorted((tmp_path / "v" / "ref").iterdir())
    assert len(refs) == 3 and all(read_image(path).shape[:2] == (48, 64) for path in refs)
    with pytest.raises(SystemExit):
        main(["synth-views", "--photos", str(photo_dir), "--out", str(tmp_path / "w"), "--size", "64"])
