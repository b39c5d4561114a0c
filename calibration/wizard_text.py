"""Wording of the calibration wizard's instructions, from what the coverage model says is missing.

Directions are those of the camera's own image (what the wizard page shows next to the instruction), not the
operator's: an operator facing the camera has the image's left on their right. Tilts follow
``calibration.coverage``'s sign convention: "tilt it left" means turn the board's printed face toward the
image's left, so that its left edge (as the camera sees it) is farther from the camera than its right edge.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from calibration.coverage import CameraCoverage

TiltDirection = str  # "left", "right", "up", "down"

REGION_NAMES: tuple[tuple[str, ...], ...] = (
    ("top-left", "top", "top-right"),
    ("left", "centre", "right"),
    ("bottom-left", "bottom", "bottom-right"),
)

TILT_PHRASES: dict[str, str] = {
    "left": "tilt it left (its left edge, as the camera sees it, farther away)",
    "right": "tilt it right (its right edge, as the camera sees it, farther away)",
    "up": "tilt it up (its top edge, as the camera sees it, farther away)",
    "down": "tilt it down (its bottom edge, as the camera sees it, farther away)",
}


def uncovered_region(covered: npt.NDArray[np.bool_]) -> str | None:
    """The image region most in need of corners: a whole side ("right side") or one of 3x3 regions.

    ``covered`` is the (rows, cols) grid of cells that have seen corners; None when every cell has.
    """
    if covered.all():
        return None
    rows = np.array_split(np.arange(covered.shape[0]), 3)
    cols = np.array_split(np.arange(covered.shape[1]), 3)
    empty = np.array([[float((~covered[np.ix_(r, c)]).mean()) for c in cols] for r in rows])
    sides = {
        "left side": float(empty[:, 0].mean()),
        "right side": float(empty[:, 2].mean()),
        "top": float(empty[0, :].mean()),
        "bottom": float(empty[2, :].mean()),
    }
    side, side_score = max(sides.items(), key=lambda kv: kv[1])
    i, j = np.unravel_index(int(np.argmax(empty)), empty.shape)
    if side_score >= 0.75 and side_score >= float(empty[i, j]) - 0.1:
        return side
    return REGION_NAMES[int(i)][int(j)]


def region_phrase(region: str) -> str:
    return f"move the board toward the {region} of its image"


def distance_phrase(closer: bool) -> str:
    return "bring the board closer" if closer else "step back with the board (hold it farther away)"


def tilt_phrase(direction: TiltDirection) -> str:
    return TILT_PHRASES[direction]


def views_phrase(n_more: int) -> str:
    return f"hold the board still in {n_more} more new pose{'s' if n_more != 1 else ''}"


def camera_instruction(camera_id: str, phrases: list[str]) -> str:
    """One instruction for a camera from its (at most two) most important phrases."""
    return f"{camera_id}: " + " and ".join(phrases[:2])


def unseen_instruction(camera_id: str) -> str:
    return f"{camera_id} has not seen the board yet: is it covered or pointed away?"


def partial_instruction(camera_id: str, min_corners: int) -> str:
    return (
        f"{camera_id} has seen the board only partly (fewer than {min_corners} corners): "
        "bring the whole board into its view"
    )


def pair_instruction(a: str, b: str, shared: int, needed: int) -> str:
    if shared == 0:
        return f"{a} and {b} share no views yet: hold the board where both see it"
    return (
        f"{a} and {b} share {shared} of {needed} views needed: hold the board where both see it, in new poses"
    )


def second_link_instruction(camera_id: str, linked_to: str, candidate: str | None) -> str:
    other = candidate if candidate is not None else "another camera"
    return (
        f"{camera_id} is linked only to {linked_to}: also hold the board where {camera_id} and {other} both "
        "see it (a second link makes its pose more reliable)"
    )


ENOUGH = "coverage is enough: solve now, or keep adding views to improve it"


def instructions(
    cams: Mapping[str, CameraCoverage],
    groups: list[list[str]],
    shared: Mapping[tuple[str, str], int],
    together: Mapping[tuple[str, str], int],
    order: list[str],
    *,
    need: int,
    min_corners: int,
    with_corners: set[str],
    enough: bool,
    prefer_two_links: bool,
) -> list[str]:
    """The operator's instructions, most important first.

    Cameras that never saw the board, then those that saw too little of it, then each camera short of enough
    (least covered first, one instruction each), then pairs that would link the camera groups (``groups``:
    cameras connected by pairs with ``need`` shared views; ``together``: offers in which two cameras saw the
    board at once, accepted or not, to pick the pair most likely to see it together).
    """
    index = {c: i for i, c in enumerate(order)}

    def key(a: str, b: str) -> tuple[str, str]:
        return (a, b) if index[a] < index[b] else (b, a)

    out = [unseen_instruction(k) for k, cc in cams.items() if cc.n_views == 0 and cc.times_seen == 0]
    out += [
        partial_instruction(k, min_corners)
        for k, cc in cams.items()
        if cc.n_views == 0 and cc.times_seen > 0 and k not in with_corners
    ]
    for cc in sorted(cams.values(), key=lambda x: x.fraction):
        if not cc.enough and (cc.n_views or cc.camera_id in with_corners) and cc.phrases:
            out.append(camera_instruction(cc.camera_id, list(cc.phrases)))
    seen = [g for g in groups if any(cams[k].times_seen for k in g)]
    if len(groups) > 1 and seen:
        main = seen[0]
        for g in seen[1:]:
            a, b = key(*max(((x, y) for x in main for y in g),
                            key=lambda p: (shared[key(*p)], together.get(key(*p), 0), -abs(index[p[0]] - index[p[1]]))))  # fmt: skip
            out.append(pair_instruction(a, b, shared[(a, b)], need))
            main = main + g
    if not enough:
        return out
    out.append(ENOUGH)
    if not prefer_two_links or need == 0 or len(order) < 3:
        return out
    hints = []
    for k in order:
        links = [o for o in order if o != k and shared[key(k, o)] >= need]
        if len(links) == 1:
            others = [o for o in order if o not in (k, links[0])]
            best = max(others, key=lambda o: (shared[key(k, o)], together.get(key(k, o), 0)))
            known = shared[key(k, best)] or together.get(key(k, best), 0)
            hints.append(second_link_instruction(k, links[0], best if known else None))
    return out + hints[:3]
