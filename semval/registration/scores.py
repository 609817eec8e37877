"""The verdict against ground truth: its precision and recall over the registered images,
with the tie rules of an even split. Apart from the verdict, so that the statistics stage
reads a finished registration table without importing the verdict's machinery."""

from __future__ import annotations

import pandas as pd


def gt_scores(img: pd.DataFrame) -> dict:
    """:func:`verdict_scores` with the tie rules: the groups of the largest group's size (the
    reference is one of them) are all candidate references; and when the suspected images are
    exactly half of the registered ones (a fold of two equal halves, one of them perhaps cut
    into two groups), calling the other half is as right."""
    sizes = img[img["registered"]].groupby("group").size()
    best = verdict_scores(img, sorted(sizes[sizes == sizes.max()].index) if len(sizes) else None)
    registered = img["registered"]
    if 2 * int((registered & img["misregistered"]).sum()) == int(registered.sum()):
        other = verdict_scores(img.assign(misregistered=registered & ~img["misregistered"]))
        if other["fp"] + other["fn"] < best["fp"] + best["fn"]:
            best = other
    return best


def verdict_scores(img: pd.DataFrame, tied: list[int] | None = None) -> dict:
    """Precision/recall of ``misregistered`` vs ``gt_misregistered`` over registered images.

    ``tied``: groups of the reference's size; in such an even split either may be called the
    reference (the groups are what must be right), so the best of them is scored.
    """
    r = img[img["registered"]]
    best = None
    for ref in (tied or [None]):
        called = r["misregistered"] if ref is None else (r["group"] != ref)
        tp = int((called & r["gt_misregistered"]).sum())
        fp = int((called & ~r["gt_misregistered"]).sum())
        fn = int((~called & r["gt_misregistered"]).sum())
        score = {"tp": tp, "fp": fp, "fn": fn, "gt_misregistered": tp + fn, "called": tp + fp,
                 "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0}
        if best is None or score["fp"] + score["fn"] < best["fp"] + best["fn"]:
            best = score
    return best
