"""viewer.labels: class names and boxes read from the raw tree a build recorded, over small real trees in the
sources' layouts (ImageNet's synset mapping, Objects365 and COCO annotation JSON, Open Images box CSVs), and
the files that do not read (one warning, no names or boxes, never an exception on the page)."""

from __future__ import annotations

import json
import os

import pytest

from viewer.labels import MAX_SYNSET_FILE, Labels, annotation_file


def test_synset_names_skip_lines_that_are_no_synset(tmp_path):
    (tmp_path / "imagenet").mkdir()
    (tmp_path / "imagenet" / "LOC_synset_mapping.txt").write_text(
        "# WordNet ids\nn01440764 tench, Tinca tinca\nn01443537\tgoldfish\nn0144 short\nx01443537 not an id\n"
        "n01530575 \n")
    labels = Labels()
    assert labels.names(tmp_path) == {"n01440764": "tench, Tinca tinca", "n01443537": "goldfish"}
    assert labels.names(None) == {} and labels.names(tmp_path / "gone") == {}


def test_synset_files_that_do_not_read_give_no_names(tmp_path, caplog):
    big = tmp_path / "big" / "imagenet"
    big.mkdir(parents=True)
    with open(big / "synset_words.txt", "wb") as f:  # sparse: no disk used
        f.truncate(MAX_SYNSET_FILE + 1)
    folder = tmp_path / "folder" / "imagenet" / "words.txt"
    folder.mkdir(parents=True)
    labels = Labels()
    with caplog.at_level("WARNING", logger="viewer.labels"):
        assert labels.names(tmp_path / "big") == {} and labels.names(tmp_path / "folder") == {}
        assert labels.names(tmp_path / "big") == {}  # remembered: not read (nor warned about) again
    assert [m.split(": does not read ")[0] for m in caplog.messages] == [str(big / "synset_words.txt"), str(folder)]
    assert "larger than 64 MiB" in caplog.messages[0] and "Is a directory" in caplog.messages[1]


def _coco_json(path, images: dict[int, list], categories: dict[int, str], junk: list) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    anns = [{"id": i, "image_id": img, "category_id": c, "bbox": box}
            for i, (img, c, box) in enumerate((img, c, box) for img, boxes in images.items() for c, box in boxes)]
    path.write_text(json.dumps({"images": [{"id": i} for i in images], "annotations": anns + junk,
                                "categories": [{"id": k, "name": v} for k, v in categories.items()]}))


def test_objects365_boxes_by_version_and_malformed_annotations(tmp_path):
    junk = [{"id": 90, "image_id": 7, "category_id": 1, "bbox": [1, 2, 3]},  # three numbers: no box
            {"id": 91, "image_id": 7, "category_id": 1},  # no bbox
            {"id": 92, "category_id": 1, "bbox": [0, 0, 1, 1]},  # no image
            "not an object"]
    _coco_json(tmp_path / "objects365" / "annotations" / "zhiyuan_objv2_train.json",
               {7: [(1, [10, 20, 30, 40]), (2, [0, 0, 5, 5])], 8: [(1, [1, 1, 1, 1])]}, {1: "person", 2: "cup"}, junk)
    _coco_json(tmp_path / "objects365" / "objects365_val.json", {7: [(3, [2, 2, 2, 2])]}, {}, [])
    labels = Labels()
    row = {"source": "objects365", "source_split": "train"}
    boxes, path = labels.boxes(tmp_path, row, {"objects365_image_id": 7})
    assert path == str(tmp_path / "objects365" / "annotations" / "zhiyuan_objv2_train.json")
    assert sorted(boxes) == [("cup", 0.0, 0.0, 5.0, 5.0), ("person", 10.0, 20.0, 30.0, 40.0)]
    v1 = labels.boxes(tmp_path, {"source": "objects365", "source_split": "val"},
                      {"objects365_image_id": 7, "objects365_version": "v1"})
    assert v1 == ([("3", 2.0, 2.0, 2.0, 2.0)], str(tmp_path / "objects365" / "objects365_val.json"))  # unnamed: id
    assert annotation_file(tmp_path, "objects365", "train", {"objects365_version": "v9"}) is None
    assert annotation_file(tmp_path, "objects365", "test", None) is None  # a split the source has no file for
    assert annotation_file(tmp_path, "lvis", "val", None) == tmp_path / "lvis" / "lvis_v1_val.json"
    assert labels.boxes(None, row, {"objects365_image_id": 7}) == ([], None)  # the raw tree is not recorded
    assert labels.boxes(tmp_path, row, "7") == ([], None)
    assert labels.boxes(tmp_path, {"source": "coco", "source_split": "val2017"}, {"coco_image_id": 7}) == \
        ([], None)  # the annotation file is not in this tree
    assert labels.boxes(tmp_path, row, {"objects365_image_id": "7"}) == ([], None)  # not an integer id
    assert labels.boxes(tmp_path, row, {"objects365_image_id": True}) == ([], None)


def test_coco_annotation_file_that_does_not_parse(tmp_path, caplog):
    ann = tmp_path / "coco" / "annotations" / "instances_train2017.json"
    ann.parent.mkdir(parents=True)
    ann.write_text('{"annotations": [{"image_id": 1, "bbox": [0, 0, 1, 1]}, ')
    labels = Labels()
    row = {"source": "coco", "source_split": "train2017"}
    with caplog.at_level("WARNING", logger="viewer.labels"):
        assert labels.boxes(tmp_path, row, {"coco_image_id": 1}) == ([], str(ann))
        assert labels.boxes(tmp_path, row, {"coco_image_id": 1}) == ([], str(ann))  # not read again
    assert len(caplog.messages) == 1 and caplog.messages[0].startswith(f"{ann}: does not read (")


@pytest.fixture()
def oi_root(tmp_path):
    oi = tmp_path / "openimages"
    (oi / "annotations").mkdir(parents=True)
    (oi / "annotations" / "validation-annotations-bbox.csv").write_text(
        "ImageID,Source,LabelName,Confidence,XMin,XMax,YMin,YMax\n"
        "0001eeaf4aed83f9,xclick,/m/0cmf2,1,0.25,0.75,0.5,1.0\n"
        "0001eeaf4aed83f9,xclick,/m/unnamed,1,0,0.5,0,0.5\n"
        "0004886b7d043cfd,xclick,/m/0cmf2,1,0,1,0,1\n")
    (oi / "oidv7-class-descriptions-boxable.csv").write_text("LabelName,DisplayName\n/m/0cmf2,Airplane\n")
    return tmp_path


def test_open_images_boxes_in_original_pixels(oi_root):
    labels = Labels()
    row = {"source": "openimages", "source_split": "validation", "id": "openimages/validation/0001eeaf4aed83f9",
           "orig_width": 200, "orig_height": 100}
    boxes, path = labels.boxes(oi_root, row, None)
    assert path == str(oi_root / "openimages" / "annotations" / "validation-annotations-bbox.csv")
    assert sorted(boxes) == [("/m/unnamed", 0.0, 0.0, 100.0, 50.0), ("Airplane", 50.0, 50.0, 100.0, 50.0)]
    assert labels.boxes(oi_root, {**row, "orig_width": None}, None) == ([], None)  # no size: no pixels
    assert labels.boxes(oi_root, {**row, "source_split": "test"}, None) == ([], None)  # no box file


def test_open_images_box_file_that_does_not_read(oi_root, caplog):
    csv = oi_root / "openimages" / "annotations" / "validation-annotations-bbox.csv"
    csv.write_text("ImageID,LabelName\n0001eeaf4aed83f9,/m/0cmf2\n")  # no coordinates
    os.remove(oi_root / "openimages" / "oidv7-class-descriptions-boxable.csv")
    labels = Labels()
    row = {"source": "openimages", "source_split": "validation", "id": "openimages/validation/0001eeaf4aed83f9",
           "orig_width": 200, "orig_height": 100}
    with caplog.at_level("WARNING", logger="viewer.labels"):
        assert labels.boxes(oi_root, row, None) == ([], None)
        assert labels.boxes(oi_root, row, None) == ([], None)
    assert len(caplog.messages) == 1 and "is not an Open Images box CSV with columns ImageID, LabelName, XMin" in \
        caplog.messages[0]
