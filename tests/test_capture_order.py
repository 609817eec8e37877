"""The capture order decision: ordered sets come out ordered, shuffled sets unordered."""

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from semval.registration.order import capture_exif, capture_times, decide_order, exif_evidence
from semval.registration.verdict import RegistrationOptions, order_options

OPTS = order_options(RegistrationOptions.from_config())


def _orbit_pairs(names: list[str], rng) -> pd.DataFrame:
    """Exhaustive matching of a one-pass orbit in capture order ``names``: every pair verified,
    inliers falling with the distance round the orbit, and strong doppelganger pairs between
    the two alike sides (k, k + n/2), as an object whose two sides look alike gives."""
    n = len(names)
    rows = []
    for a in range(n):
        for b in range(a + 1, n):
            gap = min(b - a, n - (b - a))
            inliers = 900 / gap + rng.integers(0, 60)
            if abs(gap - n // 2) <= 1:
                inliers = 250 + rng.integers(0, 60)
            rows.append((names[a], names[b], int(max(inliers, 31))))
    return pd.DataFrame(rows, columns=["image_name1", "image_name2", "inliers"])


@pytest.mark.parametrize("seed, count", [(seed, 24) for seed in range(5)] + [(5, 8), (6, 8)])
def test_names_in_capture_order_are_ordered_and_shuffled_names_are_not(seed, count):
    """Also at 8 photos (the smallest Strecha set), where a window of a few names would span
    most of the set and a random order would reach the same share by chance."""
    rng = np.random.default_rng(seed)
    names = [f"img_{k:03d}.jpg" for k in range(count)]
    ordered = decide_order("images", "exhaustive", "auto", names, _orbit_pairs(names, rng), {}, OPTS)
    assert ordered.order == "names" and ordered.sequence == names
    shuffled = list(rng.permutation(names))  # shuffled[k] is the k-th photo taken
    unordered = decide_order("images", "exhaustive", "auto", names, _orbit_pairs(shuffled, rng), {}, OPTS)
    # nearly every pair of names is verified, so the consecutive names are linked whatever the order
    assert unordered.evidence["consecutive_strong_share"] == 1.0
    assert unordered.order == "none" and unordered.sequence == [] and not unordered.ordered


def test_exif_times_that_never_decrease_in_name_order_order_the_names():
    rng = np.random.default_rng(0)
    names = [f"img_{k:03d}.jpg" for k in range(20)]
    shuffled_graph = _orbit_pairs(list(rng.permutation(names)), rng)
    times = {n: 1000.0 + 2 * k for k, n in enumerate(names)}
    assert decide_order("images", "exhaustive", "auto", names, shuffled_graph, times, OPTS).order == "exif"
    constant = dict.fromkeys(names, 1000.0)
    assert decide_order("images", "exhaustive", "auto", names, shuffled_graph, constant, OPTS).order == "none"
    backwards = {n: 1000.0 - k for k, n in enumerate(names)}
    assert decide_order("images", "exhaustive", "auto", names, shuffled_graph, backwards, OPTS).order == "none"
    assert not exif_evidence({**times, names[3]: None}, names)["exif_monotonic"]  # one photo without a time


def test_exif_times_order_renamed_photos_and_photos_of_unsynchronised_cameras_are_not_ordered():
    """Renamed or merged photos of one camera: the names say nothing, the times give the
    capture order, and the sequence is the time order. Two photographers shooting at once
    interleave in time: consecutive times are no stronger neighbours than any, so no order."""
    rng = np.random.default_rng(1)
    taken = [f"IMG_{k:04d}.jpg" for k in range(24)]  # in capture order
    renamed = {n: f"photo-{m:03d}.jpg" for n, m in zip(taken, rng.permutation(len(taken)))}
    capture = [renamed[n] for n in taken]
    graph = _orbit_pairs(capture, rng)
    times = {renamed[n]: 5000.0 + 3 * k for k, n in enumerate(taken)}
    names = sorted(capture)
    decision = decide_order("images", "exhaustive", "auto", names, graph, times, OPTS)
    assert decision.order == "exif" and decision.sequence == capture
    assert decision.evidence["time_ordered"] and not decision.evidence["exif_monotonic"]
    assert decision.evidence["time_consecutive_strong_share"] == 1.0
    assert decide_order("images", "exhaustive", "auto", names, graph, {}, OPTS).order == "none"
    forced = decide_order("images", "exhaustive", "exif", names, graph, times, OPTS)
    assert forced.forced and forced.sequence == capture
    half = len(capture) // 2  # two cameras at once: the first and second half of the pass, interleaved
    together = {n: 5000.0 + 2 * (k % half) + k // half for k, n in enumerate(capture)}
    mixed = decide_order("images", "exhaustive", "auto", names, graph, together, OPTS)
    assert mixed.order == "none" and not mixed.evidence["time_ordered"]


def test_photos_of_two_cameras_are_a_collection_whatever_their_names_and_times():
    """Two people's folders merged: each camera's photos are in order, by name and by time,
    but one camera's follow the other's, so the junction between them joins the end of one
    pass to the start of the other. Neither names nor times are taken; video and sequential
    matching still are, and the scene's order key still forces one."""
    rng = np.random.default_rng(2)
    first, second = [f"B_{k:03d}.jpg" for k in range(12)], [f"A_{k:03d}.jpg" for k in range(12)]
    capture = first + second  # taken in this order; sorted names put the second camera first
    graph = _orbit_pairs(capture, rng)
    names = sorted(capture)
    times = {n: 9000.0 + 2 * k for k, n in enumerate(second)} | {n: 100.0 + 2 * k for k, n in enumerate(first)}
    one = dict.fromkeys(capture, "Panasonic DMC-LX5")
    two = dict.fromkeys(first, "Panasonic DMC-LX5") | dict.fromkeys(second, "Apple iPhone 12")
    assert decide_order("images", "exhaustive", "auto", names, graph, {}, OPTS, one).order == "names"
    assert decide_order("images", "exhaustive", "auto", names, graph, times, OPTS, one).order == "exif"
    for clocks in ({}, times):
        mixed = decide_order("images", "exhaustive", "auto", names, graph, clocks, OPTS, two)
        assert mixed.order == "none" and mixed.evidence["exif_cameras"] == 2
    assert decide_order("images", "sequential", "auto", names, graph, times, OPTS, two).order == "sequential"
    assert decide_order("images", "exhaustive", "names", names, graph, times, OPTS, two).order == "names"
    unknown = dict.fromkeys(first, "Panasonic DMC-LX5") | dict.fromkeys(second)  # no camera recorded
    assert decide_order("images", "exhaustive", "auto", names, graph, {}, OPTS, unknown).order == "names"


def test_a_video_or_sequential_matching_is_ordered_only_when_its_frames_are_linked():
    names = [f"frame_{k:04d}.jpg" for k in range(12)]
    chain = pd.DataFrame([(names[k], names[k + 1], 200) for k in range(11)],
                         columns=["image_name1", "image_name2", "inliers"])
    assert decide_order("video", "sequential", "auto", names, chain, {}, OPTS).order == "video"
    assert decide_order("images", "sequential", "auto", names, chain, {}, OPTS).order == "sequential"
    broken = chain.iloc[::2]  # half the consecutive frames share no strong pair
    assert decide_order("video", "sequential", "auto", names, broken, {}, OPTS).order == "none"
    forced = decide_order("images", "exhaustive", "exif", names, broken, {}, OPTS)
    assert forced.order == "exif" and forced.forced


def test_the_decision_is_the_same_on_every_call():
    rng = np.random.default_rng(3)
    names = [f"img_{k:03d}.jpg" for k in range(16)]
    pairs = _orbit_pairs(list(rng.permutation(names)), rng)
    first = decide_order("images", "exhaustive", "auto", names, pairs, {}, replace(OPTS, order_permutations=200))
    again = decide_order("images", "exhaustive", "auto", names, pairs, {}, replace(OPTS, order_permutations=200))
    assert first.evidence == again.evidence


def test_capture_times_read_the_exif_time_and_none_without_it(tmp_path):
    from PIL import Image

    exif = Image.Exif()
    exif.get_ifd(0x8769)[0x9003] = "2011:06:14 10:20:30"
    exif.get_ifd(0x8769)[0x9291] = "25"
    Image.new("RGB", (8, 8)).save(tmp_path / "a.jpg", exif=exif)
    Image.new("RGB", (8, 8)).save(tmp_path / "b.jpg")
    (tmp_path / "c.jpg").write_bytes(b"not an image")
    times = capture_times(tmp_path, ["a.jpg", "b.jpg", "c.jpg"])
    assert times["b.jpg"] is None and times["c.jpg"] is None
    later = capture_times(tmp_path, ["a.jpg"])["a.jpg"]
    assert later == pytest.approx(times["a.jpg"]) and times["a.jpg"] % 1 == pytest.approx(0.25)


def test_capture_exif_reads_the_camera_and_none_without_it(tmp_path):
    from PIL import Image

    for name, make, model, serial in (("a.jpg", "Panasonic", "DMC-LX5", None), ("b.jpg", "Panasonic", "DMC-LX5", "F11"),
                                      ("c.jpg", None, None, None)):
        exif = Image.Exif()
        if make:
            exif[0x010F], exif[0x0110] = make, model
        if serial:
            exif.get_ifd(0x8769)[0xA431] = serial
        Image.new("RGB", (8, 8)).save(tmp_path / name, exif=exif)
    (tmp_path / "d.jpg").write_bytes(b"not an image")
    _, cameras = capture_exif(tmp_path, ["a.jpg", "b.jpg", "c.jpg", "d.jpg"])
    assert cameras == {"a.jpg": "Panasonic DMC-LX5", "b.jpg": "Panasonic DMC-LX5 F11", "c.jpg": None, "d.jpg": None}


def test_the_report_says_which_evidence_gave_the_order():
    from semval.report.html import capture_order_sentence

    by_time = {"order": "exif", "evidence": {"time_ordered": True, "time_neighbour_share": 0.93,
                                             "time_shuffled_share_mean": 0.17}}
    assert "in time order rather than name order: 0.93" in capture_order_sentence(by_time)
    assert "never decrease in name order" in capture_order_sentence({"order": "exif", "evidence": {}})
    assert "set by the scene's order key" in capture_order_sentence({"order": "exif", "forced": True})
    assert capture_order_sentence({"order": "none"}).startswith("Capture order: none found (no video")
    assert "photos of 2 cameras" in capture_order_sentence({"order": "none", "evidence": {"exif_cameras": 2}})
