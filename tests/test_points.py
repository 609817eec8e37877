"""Per-point logic has one home: figures, PLYs and validators agree on every point's label."""

import numpy as np
import pandas as pd

from semval.classes import UNLABELLED_ID
from semval.report.figures import point_table
from semval.validation.ply import labelled_points
from semval.validation.points import effective_drop, first_rows, flagged_points, label_votes, point_codes
from semval.validation.validators import semantic_consistency


def _table():
    """Points 7 (2 building, 1 unlabelled), 3 (road/car tie), 9 (3 unlabelled), 5 (car, 1 obs)."""
    rows = [(7, 2), (3, 0), (7, 2), (9, UNLABELLED_ID), (7, UNLABELLED_ID), (3, 13), (9, UNLABELLED_ID),
            (5, 13), (9, UNLABELLED_ID)]
    ids, labels = zip(*rows)
    return pd.DataFrame({"point3D_id": ids, "label_id": np.array(labels, np.uint8),
                         "X": np.arange(9.0), "Y": np.zeros(9), "Z": np.zeros(9)})


def test_point_codes_first_rows_and_flags():
    obs = _table()
    codes, ids = point_codes(obs)
    assert ids.tolist() == [7, 3, 9, 5]
    assert first_rows(codes).tolist() == [0, 1, 3, 7]
    drop = np.zeros(9, bool)
    drop[[5, 8]] = True
    assert flagged_points(codes, drop, len(ids)).tolist() == [False, True, True, False]
    # a point left with one observation loses it (COLMAP keeps no such point)
    assert effective_drop(obs, drop).tolist() == [False, True, False, False, False, True, False, True, True]


def test_figures_plys_and_validators_share_the_majority_rule():
    obs = _table()
    majority = label_votes(obs).majority
    # unlabelled observations do not vote; a tie and a point without votes have no label
    assert majority.tolist() == [2, UNLABELLED_ID, UNLABELLED_ID, 13]
    figure = point_table(obs.assign(drop_validated=False))
    assert figure.label_id.tolist() == majority.tolist()
    ply = labelled_points(obs).set_index("point3D_id")
    assert figure.set_index("point3D_id").loc[ply.index, "label_id"].tolist() == ply.label_id.tolist()
    # what consistency keeps of a point with a majority carries the label the figure shows;
    # the tied point keeps both its labels (none is shown wrong) and is shown unlabelled
    kept = ~semantic_consistency(obs)
    codes, _ = point_codes(obs)
    assert set(obs.label_id[kept & (codes == 0)]) == {2} and figure.label_id.iloc[0] == 2
    assert set(obs.label_id[kept & (codes == 1)]) == {0, 13} and figure.label_id.iloc[1] == UNLABELLED_ID
    removed = point_table(obs.assign(drop_validated=semantic_consistency(obs))).set_index("point3D_id").removed
    assert removed.to_dict() == {7: False, 3: False, 9: True, 5: True}
