"""Conflicting views and the order-free backbone they bar (semval.registration.order_free)."""

from dataclasses import replace

import numpy as np
import pandas as pd

from semval.registration.order_free import Backbone, conflicts_by_image, overlap_table
from semval.registration.pairs import Evidence, Pose
from semval.registration.verdict import RegistrationOptions

OPTIONS = RegistrationOptions.from_config()


def _camera():
    import pycolmap

    return pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 500.0, 640, 480)


def _looking_at_wall(x: float, image_id: int, observes: np.ndarray, count: int) -> Pose:
    """A camera at (x, 0, 0) looking along +z at a wall at z = 10; keypoint k observes point
    ``observes[k]``."""
    ids = np.full(count, -1, np.int64)
    ids[: len(observes)] = observes
    return Pose(image_id, np.eye(3), -np.array([x, 0.0, 0.0]), _camera(), ids)


def _wall(rng, count: int, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.c_[rng.uniform(-4, 4, count), rng.uniform(-3, 3, count), np.full(count, 10.0)]
    return np.arange(offset, offset + count), xyz


def test_a_fold_lays_two_places_onto_one_and_their_views_conflict():
    """Two images the model places side by side before one wall: when they observe the same
    points of it (true neighbours) they do not conflict; when each observes only points of
    its own (two places laid onto one, each side's structure never seen by the other) they
    do. An image looking away sees none of them and conflicts with nothing."""
    rng = np.random.default_rng(0)
    ids_a, xyz_a = _wall(rng, 200)
    ids_b, xyz_b = _wall(rng, 200, offset=200)
    points = (np.r_[ids_a, ids_b], np.r_[xyz_a, xyz_b])
    away = Pose(4, np.diag([-1.0, 1.0, -1.0]), np.zeros(3), _camera(), np.full(300, -1))
    poses = {"a.jpg": _looking_at_wall(0.0, 1, ids_a, 300),
             "neighbour.jpg": _looking_at_wall(0.5, 2, ids_a[:150], 300),
             "other_place.jpg": _looking_at_wall(0.3, 3, ids_b, 300),
             "away.jpg": away}
    table = overlap_table(poses, points, OPTIONS).set_index(["image_name1", "image_name2"])
    assert not table.loc[("a.jpg", "neighbour.jpg"), "conflicting"]
    assert table.loc[("a.jpg", "neighbour.jpg"), "shared"] == 150
    assert table.loc[("a.jpg", "other_place.jpg"), "conflicting"]
    assert table.loc[("neighbour.jpg", "other_place.jpg"), "conflicting"]
    assert table.loc[("a.jpg", "other_place.jpg"), "visible"] > 300  # both ways, most of each wall in view
    conflicts = conflicts_by_image(table.reset_index())
    assert conflicts["other_place.jpg"] == {"a.jpg", "neighbour.jpg"}
    assert "away.jpg" not in conflicts
    # a wall of their own seen from twice the distance is not "as the other sees it": no conflict
    far = replace(OPTIONS, conflict_depth_ratio=1.5)
    poses["other_place.jpg"] = Pose(3, np.eye(3), np.array([0.0, 0.0, 12.0]), _camera(), ids_b)
    table = overlap_table(poses, points, far).set_index(["image_name1", "image_name2"])
    assert ("a.jpg", "other_place.jpg") not in table.index or not table.loc[("a.jpg", "other_place.jpg"), "conflicting"]


def _evidence(rows: list[tuple[str, str, int, bool]]) -> Evidence:
    table = pd.DataFrame(rows, columns=["image_name1", "image_name2", "inliers", "contradicted"])
    return Evidence({}, table, {}, {}, {}, (np.zeros(0, np.int64), np.zeros((0, 3))), table, None)


def test_conflicts_keep_the_spanning_tree_from_joining_a_fold_through_its_doppelganger_pair():
    """Two sides of a fold (a0-a2, b0-b2), each three images that all match. The doppelganger pair
    a1-b1 is the strongest pair of all and fits the folded model (the fold lays b1 onto a1);
    the true pair a2-b0 across the fold is contradicted. Each side's neighbours of a1 and b1
    then look at the other side's co-located image and share nothing with it: conflicts.
    Without them the tree takes a1-b1 as true neighbours. With them, a1-b1 closes conflicting
    triangles only and is tried last, the tree never joins the sides, and the contradicted
    true pair is the bridge the correction between them is estimated across."""
    rows = [("a0", "a1", 300, False), ("a1", "a2", 300, False), ("a0", "a2", 250, False), ("b0", "b1", 300, False),
            ("b1", "b2", 300, False), ("b0", "b2", 250, False), ("a1", "b1", 500, False), ("a2", "b0", 200, True)]
    ev = _evidence(rows)
    reg = ["a0", "a1", "a2", "b0", "b1", "b2"]
    plain = Backbone(reg, ev, OPTIONS)
    assert ("a1", "b1") in plain.edges and plain.bridges == []
    conflicts = {"a0": {"b1"}, "a2": {"b1"}, "b0": {"a1"}, "b2": {"a1"}, "a1": {"b0", "b2"}, "b1": {"a0", "a2"}}
    barred = Backbone(reg, ev, OPTIONS, conflicts)
    sides = {frozenset(("a0", "a1", "a2")), frozenset(("b0", "b1", "b2"))}
    assert {frozenset(n for n in reg if barred.part[n] == barred.part[m]) for m in reg} == sides
    assert barred.bridges == [("a2", "b0")]
    assert barred.near("a2", "b0") and not barred.near("a1", "b1")
