"""Validators over the observation table: majority, tie and unlabelled rules, sequencing."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
from hand_models import BUILDING, CAR, CLASS_NAMES, GROUPS, ROAD, SKY, votes_frame

from semval.classes import UNLABELLED_ID as UNL
from semval.classes import group_partition
from semval.validation.points import triangulation_angles
from semval.validation.validators import (
    LabelEvidence,
    SkyAtInfinity,
    apply_in_sequence,
    group_label_ids,
    label_votes,
    motion_removal,
    semantic_consistency,
    violation_points,
)

DYNAMIC = group_label_ids(CLASS_NAMES, GROUPS, "dynamic")


def drops_per_point(frame, drop) -> list[list[bool]]:
    return [drop[frame["point3D_id"].to_numpy() == pid].tolist() for pid in frame["point3D_id"].unique()]


def test_consistency_drops_the_minority_observation():
    frame = votes_frame([[BUILDING, BUILDING, ROAD], [ROAD, ROAD]])
    drop = semantic_consistency(frame)
    assert drops_per_point(frame, drop) == [[False, False, True], [False, False]]
    assert violation_points(frame, drop) == 1


def test_two_observation_point_losing_one_is_dropped_entirely():
    frame = votes_frame([[BUILDING, BUILDING, ROAD], [BUILDING, BUILDING, BUILDING, ROAD]])
    drop = semantic_consistency(frame, min_track_length=3)
    assert drops_per_point(frame, drop) == [[True, True, True], [False, False, False, True]]
    assert violation_points(frame, drop) == 2


def test_tied_point_keeps_its_observations_as_none_is_shown_wrong():
    frame = votes_frame([[ROAD, ROAD, BUILDING, BUILDING], [SKY, CAR, ROAD], [BUILDING, ROAD]])
    votes = label_votes(frame)
    assert votes.tied.tolist() == [True, True, True]
    assert votes.majority.tolist() == [UNL, UNL, UNL]
    assert not semantic_consistency(frame).any()
    # by class group sky and car are one (dynamic): a majority of two against the road
    grouped = LabelEvidence(group_partition(CLASS_NAMES, GROUPS), 0.0)
    assert drops_per_point(frame, semantic_consistency(frame, evidence=grouped))[1] == [False, False, True]


def test_labels_of_one_group_do_not_contradict_each_other():
    names = ("road", "building", "wall", "vegetation")
    groups = {"opaque": ("building", "wall"), "transparent": ("vegetation",), "ground": ("road",)}
    frame = votes_frame([[1, 2, 2], [1, 1, 3], [0, 2, 1]])
    by_class = semantic_consistency(frame)
    by_group = semantic_consistency(frame, evidence=LabelEvidence(group_partition(names, groups), 0.0))
    assert drops_per_point(frame, by_class) == [[True, False, False], [False, False, True], [False] * 3]
    assert drops_per_point(frame, by_group) == [[False] * 3, [False, False, True], [True, False, False]]


def test_labels_near_a_class_edge_neither_vote_nor_are_dropped():
    frame = votes_frame([[BUILDING, BUILDING, ROAD], [BUILDING, ROAD, ROAD], [CAR, CAR, BUILDING], [CAR, CAR]])
    # the road observation of point 1, the roads of point 2, the cars of points 3 and 4 are at an edge
    frame["boundary_distance"] = np.array([0.1, 0.1, 0.001, 0.1, 0.002, 0.003, 0.001, 0.002, 0.1, 0.0, 0.0],
                                          np.float32)
    evidence = LabelEvidence(None, 0.01)
    assert not semantic_consistency(frame, evidence=evidence).any()
    # all vote: the minority of points 1 and 3 and the building of point 2 are dropped
    assert violation_points(frame, semantic_consistency(frame)) == 3
    # motion: point 3's only evidence is static, point 4 has none and is judged by all its labels
    assert drops_per_point(frame, motion_removal(frame, DYNAMIC, evidence=evidence)) == [
        [False] * 3, [False] * 3, [False] * 3, [True] * 2]
    assert drops_per_point(frame, motion_removal(frame, DYNAMIC))[2] == [True] * 3


def test_a_point_with_no_evidence_loses_only_its_dynamic_labels():
    """A roof line against the sky: every keypoint at the class edge, two of three say sky."""
    frame = votes_frame([[SKY, SKY, BUILDING]])
    frame["boundary_distance"] = np.float32(0.001)
    drop = motion_removal(frame, DYNAMIC, evidence=LabelEvidence(None, 0.01))
    assert drop.tolist() == [True, True, False]
    assert motion_removal(frame, DYNAMIC).all()  # when every label votes: a sky point, removed


def test_unlabelled_observations_do_not_vote_and_are_dropped():
    frame = votes_frame([[ROAD, ROAD, UNL], [ROAD, UNL, UNL], [UNL, UNL], [BUILDING, BUILDING, UNL, UNL, ROAD]])
    drop = semantic_consistency(frame)
    assert drops_per_point(frame, drop) == [
        [False, False, True], [True, True, True], [True, True], [False, False, True, True, True],
    ]


def test_min_track_length_applies_after_dropping():
    frame = votes_frame([[ROAD, ROAD, BUILDING], [ROAD, ROAD, ROAD]])
    drop = semantic_consistency(frame, min_track_length=3)
    assert drops_per_point(frame, drop) == [[True, True, True], [False, False, False]]


def test_motion_removal_removes_dynamic_majority_points():
    frame = votes_frame([
        [CAR, CAR, BUILDING],  # dynamic majority: removed
        [BUILDING, BUILDING, CAR],  # dynamic minority: kept
        [SKY, SKY, UNL, UNL, UNL],  # unlabelled do not vote: removed
        [CAR, BUILDING],  # tie with a dynamic label: removed
        [ROAD, BUILDING],  # tie without one: kept
        [UNL, UNL],  # no evidence of motion: kept
    ])
    drop = motion_removal(frame, DYNAMIC)
    assert drops_per_point(frame, drop) == [
        [True] * 3, [False] * 3, [True] * 5, [True] * 2, [False] * 2, [False] * 2,
    ]
    assert violation_points(frame, drop) == 3


def test_sky_at_a_finite_depth_is_kept_and_sky_at_infinity_removed():
    frame = votes_frame([
        [SKY, SKY, SKY],  # a roof line the network called sky, triangulated at a finite depth
        [SKY, SKY, SKY],  # a cloud: no triangulation angle to speak of
        [CAR, CAR, BUILDING],  # a car at a finite depth: still removed
        [SKY, UNL, UNL],  # one labelled observation, finite: kept too
    ])
    sky = SkyAtInfinity(sky_ids=(SKY,), finite=np.array([True, False, True, True]))
    drop = motion_removal(frame, DYNAMIC, sky=sky)
    assert drops_per_point(frame, drop) == [[False] * 3, [True] * 3, [True] * 3, [False] * 3]
    # without the rule (the seed's), every sky point goes
    seed = motion_removal(frame, DYNAMIC)
    assert drops_per_point(frame, seed) == [[True] * 3] * 4


def test_triangulation_angles_are_the_widest_angle_between_a_points_rays():
    frame = votes_frame([[BUILDING, BUILDING], [BUILDING, BUILDING, BUILDING], [BUILDING, BUILDING]])
    frame[["X", "Y", "Z"]] = np.array([[0, 0, 10.0]] * 2 + [[0, 0, 10.0]] * 3 + [[0, 0, 1000.0]] * 2)
    centres = np.array([[-1, 0, 0], [1, 0, 0],  # 2 * atan(1 / 10)
                        [-1, 0, 0], [0.5, 0, 0], [1, 0, 0],  # the widest pair is the outer one
                        [-1, 0, 0], [1, 0, 0.0]])  # far away: a tiny angle
    angles = triangulation_angles(frame, centres)
    widest = np.degrees(2 * np.arctan(0.1))
    assert angles[0] == pytest.approx(widest) and angles[1] == pytest.approx(widest)
    assert angles[2] == pytest.approx(np.degrees(2 * np.arctan(1e-3)), rel=1e-6) and angles[2] < 0.2


def test_motion_removal_ignores_dynamic_ids_absent_from_the_table():
    frame = votes_frame([[ROAD, ROAD]])
    assert not motion_removal(frame, [CAR, 17, 250]).any()


def test_inactive_observations_neither_vote_nor_are_marked():
    frame = votes_frame([[CAR, CAR, BUILDING, BUILDING, BUILDING]])
    active = np.array([True, True, False, False, True])
    assert motion_removal(frame, DYNAMIC, active=active).tolist() == [True, True, False, False, True]
    assert semantic_consistency(frame, active=active).tolist() == [False, False, False, False, True]


def test_validated_runs_consistency_then_motion_removal():
    frame = votes_frame([
        [CAR, CAR, BUILDING, BUILDING, BUILDING],  # consistency keeps the buildings: static
        [CAR, CAR, CAR, BUILDING],  # consistency keeps the cars, motion removes them
        [ROAD, ROAD],
    ])
    steps = [partial(semantic_consistency, min_track_length=2), partial(motion_removal, dynamic_ids=DYNAMIC)]
    drop = apply_in_sequence(frame, steps)
    assert drops_per_point(frame, drop) == [
        [True, True, False, False, False], [True] * 4, [False, False],
    ]
    assert violation_points(frame, drop) == 2


def test_group_label_ids_refuses_unknown_classes():
    assert DYNAMIC == [CAR, SKY]
    with pytest.raises(ValueError, match="tram"):
        group_label_ids(CLASS_NAMES, {"dynamic": ("car", "tram")}, "dynamic")


def test_empty_table():
    frame = votes_frame([])
    assert semantic_consistency(frame).shape == (0,)
    assert motion_removal(frame, DYNAMIC).shape == (0,)
    assert violation_points(frame, np.zeros(0, dtype=bool)) == 0
