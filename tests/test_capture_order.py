"""The capture order decision: ordered sets come out ordered, shuffled sets unordered."""

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from semval.registration.order import capture_times, decide_order, exif_evidence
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
