"""Capture order from evidence: is the scene's name order the order the photos were taken in?

The fold verdict along a sequence rests on one prior: frames taken a few apart are true
neighbours. That prior is only as good as the evidence that the sequence is one, so the
order is decided once per scene, from the first of these that holds:

* ``video``: frames extracted from a video (numbered in time);
* ``sequential``: the scene is matched sequentially (the user says the names are in order);
* ``exif``: every image has an EXIF capture time (DateTimeOriginal, with SubSecTimeOriginal
  where present), the times are not all equal, and either they never decrease in name order
  or, in time order, consecutive photos are markedly stronger neighbours than the rest (the
  ``names`` test below, on the time order). The sequence is then the time order: renamed or
  merged photos of one camera keep their capture order, while photos of several cameras whose
  clocks disagree fail the test;
* ``names``: consecutive names are markedly stronger neighbours than the rest: the share of
  the images' strongest verified partners that lie within ``order_window`` names of them is
  above what the same match graph gives under random name orders (a permutation test).
  With exhaustive matching on a small set nearly every pair of names is a verified pair, so
  verified consecutive pairs say nothing about order; their strength does;
* ``none``: a collection without capture order.

Any of them also needs ``ordered_fraction`` of consecutive images in its sequence to be
strong pairs: a sequence without links cannot carry the verdict. Photos of more than one
camera (EXIF Make, Model and BodySerialNumber) take neither the ``exif`` nor the ``names``
order: merged folders list one camera's photos after another's, in name or in time (clocks
differ), and the last photo of one and the first of the other are no capture neighbours;
where they look alike the verdict would take their junction for a fold. Such a set is a
collection. A scene's ``order:`` key forces the answer (``exif`` forced: the time order
where every image has a time).
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

from semval import logger
from semval.config import options_from_config
from semval.io import InputError, write_text
from semval.registration.files import CaptureOrderFiles
from semval.sfm.database import verified_pair_counts

ORDER_EVIDENCE = ("video", "sequential", "exif", "names", "none")
_DATETIME_ORIGINAL, _DATETIME_DIGITIZED, _SUBSEC_ORIGINAL, _EXIF_IFD = 0x9003, 0x9004, 0x9291, 0x8769
_MAKE, _MODEL, _BODY_SERIAL = 0x010F, 0x0110, 0xA431


@dataclass(frozen=True)
class OrderOptions:
    """The settings of the order decision: the ``registration:`` block's keys it reads."""

    min_inliers: int
    ordered_fraction: float
    order_window: int
    order_partners: int
    order_permutations: int
    order_significance: float

    @classmethod
    def from_config(cls, block: dict | None = None) -> OrderOptions:
        """From the ``registration:`` block (the keys it reads; the schema's defaults for the rest)."""
        return options_from_config(cls, "registration", block)


@dataclass
class CaptureOrder:
    """The scene's capture order and the evidence for it (``capture_order.json``)."""

    order: str  # one of ORDER_EVIDENCE
    forced: bool = False  # set by the scene's ``order:`` key
    sequence: list[str] = field(default_factory=list)  # image names in capture order ([] for none)
    evidence: dict = field(default_factory=dict)  # the figures behind the decision

    @property
    def ordered(self) -> bool:
        return self.order != "none"

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def read(cls, path: Path) -> CaptureOrder:
        return cls(**json.loads(Path(path).read_text()))


def capture_exif(image_dir: Path, names: list[str]) -> tuple[dict[str, float | None], dict[str, str | None]]:
    """Each image's EXIF capture time in seconds, DateTimeOriginal (else DateTimeDigitized)
    with SubSecTimeOriginal, and its camera, Make, Model and BodySerialNumber (None: not
    recorded). Only the EXIF block is read, not the pixels."""
    from PIL import Image

    times, cameras = {}, {}
    for name in names:
        try:
            with Image.open(Path(image_dir) / name) as image:
                main = image.getexif()
                exif = main.get_ifd(_EXIF_IFD)
        except (OSError, SyntaxError, ValueError):
            times[name] = cameras[name] = None
            continue
        stamp = exif.get(_DATETIME_ORIGINAL) or exif.get(_DATETIME_DIGITIZED)
        times[name] = _seconds(stamp, exif.get(_SUBSEC_ORIGINAL))
        identity = [str(value).strip().rstrip("\x00") for value in
                    (main.get(_MAKE), main.get(_MODEL), exif.get(_BODY_SERIAL)) if value]
        cameras[name] = " ".join(identity) or None
    return times, cameras


def capture_times(image_dir: Path, names: list[str]) -> dict[str, float | None]:
    """Each image's EXIF capture time in seconds (None: no time): :func:`capture_exif`."""
    return capture_exif(image_dir, names)[0]


def _seconds(stamp, subsec) -> float | None:
    if not isinstance(stamp, str):
        return None
    try:
        moment = datetime.strptime(stamp.strip().rstrip("\x00"), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    digits = re.sub(r"\D", "", str(subsec or ""))
    return moment.timestamp() + (float(f"0.{digits}") if digits else 0.0)


def exif_evidence(times: dict[str, float | None], names: list[str]) -> dict:
    """Whether the EXIF times put the names in order: all present, not all equal, and never
    decreasing in name order."""
    values = [times.get(n) for n in names]
    present = [v for v in values if v is not None]
    steps = np.diff(present) if len(present) == len(values) else np.zeros(0)
    return {"exif_times": len(present), "exif_distinct": len(set(present)),
            "exif_monotonic": bool(len(present) == len(values) and len(set(present)) > 1 and (steps >= 0).all())}


def time_order(times: dict[str, float | None], names: list[str]) -> list[str] | None:
    """The names sorted by EXIF capture time (name order among equal times), or None where an
    image has no time or all the times are equal."""
    values = [times.get(n) for n in names]
    if any(v is None for v in values) or len(set(values)) < 2:
        return None
    return [n for _, n in sorted(zip(values, names))]


def strong_pairs(pairs: pd.DataFrame, names: list[str], min_inliers: int) -> pd.DataFrame:
    """The verified pairs with at least ``min_inliers`` inliers, as name positions (a, b, inliers)."""
    position = {n: k for k, n in enumerate(names)}
    strong = pairs[(pairs["inliers"] >= min_inliers) & pairs["image_name1"].isin(position)
                   & pairs["image_name2"].isin(position)]
    a = strong["image_name1"].map(position).to_numpy()
    b = strong["image_name2"].map(position).to_numpy()
    return pd.DataFrame({"a": np.minimum(a, b), "b": np.maximum(a, b), "inliers": strong["inliers"].to_numpy()})


def consecutive_share(strong: pd.DataFrame, count: int) -> float:
    """Share of consecutive names that are strong pairs."""
    if count < 2:
        return 0.0
    return float(((strong["b"] - strong["a"]) == 1).sum() / (count - 1))


def neighbour_statistic(partners: np.ndarray, position: np.ndarray, window: int) -> float:
    """Share of the images' strongest partners (row k: image k's, -1 padded) that lie within
    ``window`` of them, with the names at ``position`` (position[k]: image k's place in the
    name order)."""
    known = partners >= 0
    if not known.any():
        return 0.0
    gaps = np.abs(position[np.where(known, partners, 0)] - position[:, None])
    return float(((gaps <= window) & known).sum() / known.sum())


def names_evidence(strong: pd.DataFrame, count: int, opts: OrderOptions) -> dict:
    """The neighbour statistic of the name order (``strong``'s positions) against random
    orders of the same graph (seeded: the decision is reproducible): p = share of
    permutations as strong."""
    both = pd.concat([strong.rename(columns={"a": "k", "b": "j"}), strong.rename(columns={"b": "k", "a": "j"})])
    both = both.sort_values(["k", "inliers", "j"], ascending=[True, False, True], kind="stable")
    top = both.groupby("k").head(opts.order_partners)
    partners = np.full((count, opts.order_partners), -1, dtype=np.int64)
    rank = top.groupby("k").cumcount().to_numpy()
    partners[top["k"].to_numpy(), rank] = top["j"].to_numpy()
    observed = neighbour_statistic(partners, np.arange(count), opts.order_window)
    rng = np.random.default_rng(0)
    shuffled = np.array([neighbour_statistic(partners, rng.permutation(count), opts.order_window)
                         for _ in range(opts.order_permutations)])
    p = (1 + int((shuffled >= observed).sum())) / (1 + len(shuffled))
    return {"neighbour_share": round(observed, 4), "shuffled_share_mean": round(float(shuffled.mean()), 4),
            "shuffled_share_p99": round(float(np.quantile(shuffled, 0.99)), 4), "names_p": round(p, 5),
            "names_ordered": bool(p <= opts.order_significance)}


def decide_order(source: str, matching: str, forced: str, names: list[str], pairs: pd.DataFrame,
                 times: dict[str, float | None], opts: OrderOptions,
                 cameras: dict[str, str | None] | None = None) -> CaptureOrder:
    """The scene's capture order (module docstring): ``source`` video | images | synthetic,
    ``matching`` exhaustive | sequential, ``forced`` the scene's ``order:`` (auto: decide),
    ``times`` and ``cameras`` each image's EXIF capture time and camera (:func:`capture_exif`)."""
    names = sorted(names)
    by_time = time_order(times, names)
    strong = strong_pairs(pairs, names, opts.min_inliers)
    evidence = {"images": len(names), "consecutive_strong_share": round(consecutive_share(strong, len(names)), 4),
                **exif_evidence(times, names),
                "exif_cameras": len({cameras.get(n) for n in names} - {None}) if cameras else 0}
    if forced != "auto":
        sequence = by_time if forced == "exif" and by_time else names
        return CaptureOrder(forced, True, [] if forced == "none" else sequence, evidence)
    evidence.update(names_evidence(strong, len(names), opts))
    evidence.update(_time_evidence(pairs, by_time, names, opts))
    one_camera = evidence["exif_cameras"] <= 1
    claims = [("video", source == "video", names), ("sequential", matching == "sequential", names),
              ("exif", one_camera and evidence["exif_monotonic"], names),
              ("exif", one_camera and evidence.get("time_ordered", False), by_time),
              ("names", one_camera and evidence["names_ordered"], names)]
    order, sequence = next(((name, seq) for name, holds, seq in claims if holds), ("none", []))
    share = evidence["time_consecutive_strong_share"] if sequence is by_time else evidence["consecutive_strong_share"]
    if share < opts.ordered_fraction:
        order, sequence = "none", []
    return CaptureOrder(order, False, sequence, evidence)


def _time_evidence(pairs: pd.DataFrame, by_time: list[str] | None, names: list[str], opts: OrderOptions) -> dict:
    """The ``names`` test on the EXIF time order, where it is not the name order."""
    if by_time is None or by_time == names:
        return {}
    strong = strong_pairs(pairs, by_time, opts.min_inliers)
    test = names_evidence(strong, len(by_time), opts)
    return {"time_consecutive_strong_share": round(consecutive_share(strong, len(by_time)), 4),
            "time_neighbour_share": test["neighbour_share"], "time_shuffled_share_mean": test["shuffled_share_mean"],
            "time_p": test["names_p"], "time_ordered": test["names_ordered"]}


def capture_order_stage(files: CaptureOrderFiles, options: OrderOptions) -> CaptureOrder:
    """The capture_order stage: ``capture_order.json`` of one scene from its database and
    images; ``files.order`` is the scene's ``order:`` (auto: decide from the evidence)."""
    forced = files.order
    if forced not in ("auto", *ORDER_EVIDENCE):
        raise InputError(f"order '{forced}': use auto or one of {', '.join(ORDER_EVIDENCE)}")
    names, pairs = verified_pair_counts(files.database)
    times, cameras = capture_exif(files.images, names) if files.source == "images" else ({}, {})
    decision = decide_order(files.source, files.matching, forced, names, pairs, times, options, cameras)
    write_text(Path(files.output), decision.to_json())
    logger.info("%s: capture order %s%s (%s)", files.scene, decision.order, " (forced by the scene's order key)"
                if decision.forced else "", ", ".join(f"{k} {v}" for k, v in decision.evidence.items()))
    return decision
