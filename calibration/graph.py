"""The co-visibility graph: cameras are nodes, views in which two cameras both saw the target are edges.

Checked before any solve: a camera that never saw the target, or a group of cameras that shares no view with
the rest, makes the extrinsics unobservable. ``check_connected`` raises ``DisconnectedGraphError`` naming the
groups and what to do, instead of a solve that diverges at the end.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from calibration.errors import CalibrationError
from calibration.observations import ObservationSet


class DisconnectedGraphError(CalibrationError):
    """Some cameras share no view with the others: their relative poses cannot be found."""

    def __init__(self, message: str, groups: list[list[str]]) -> None:
        super().__init__(message)
        self.groups = groups


@dataclass(frozen=True, slots=True)
class CoVisibility:
    """Shared-view counts between cameras."""

    camera_ids: list[str]
    shared_views: npt.NDArray[
        np.int64
    ]  # (C, C) views in which both cameras saw the target (diagonal: own views)

    def components(self) -> list[list[str]]:
        """Groups of cameras connected through shared views (each group sorted as in camera_ids)."""
        adj = csr_matrix((self.shared_views > 0) & ~np.eye(len(self.camera_ids), dtype=bool))
        n, labels = connected_components(adj, directed=False)
        groups = [[c for c, lab in zip(self.camera_ids, labels, strict=True) if lab == k] for k in range(n)]
        groups.sort(key=lambda g: self.camera_ids.index(g[0]))
        return groups

    def spanning_tree(self, min_shared: int = 1) -> list[tuple[int, int]]:
        """Edges (parent, child) of a maximum spanning tree by shared views, as pairs of camera indices.

        Not rooted; ``init`` walks it from the reference camera.
        """
        w = self.shared_views.astype(np.float64).copy()
        np.fill_diagonal(w, 0.0)
        w[w < min_shared] = 0.0
        top = w.max() + 1.0
        cost = np.where(w > 0, top - w, 0.0)  # minimum spanning tree of (top - shared) = maximum by shared
        tree = minimum_spanning_tree(csr_matrix(cost)).tocoo()
        return [(int(i), int(j)) for i, j in zip(tree.row, tree.col, strict=True)]

    def edges(self) -> list[tuple[str, str, int]]:
        out = []
        n = len(self.camera_ids)
        for i in range(n):
            for j in range(i + 1, n):
                if self.shared_views[i, j] > 0:
                    out.append((self.camera_ids[i], self.camera_ids[j], int(self.shared_views[i, j])))
        return out


def covisibility(obs: ObservationSet) -> CoVisibility:
    index = {c: i for i, c in enumerate(obs.camera_ids)}
    per_view: dict[int, list[int]] = defaultdict(list)
    for o in obs.observations:
        per_view[o.view].append(index[o.camera_id])
    n = len(obs.camera_ids)
    m = np.zeros((n, n), dtype=np.int64)
    for cams in per_view.values():
        c = np.asarray(sorted(set(cams)))
        m[np.ix_(c, c)] += 1
    return CoVisibility(list(obs.camera_ids), m)


def check_connected(obs: ObservationSet, *, min_views: int = 3) -> CoVisibility:
    """The co-visibility graph, or DisconnectedGraphError before any solving (with what to do)."""
    cov = covisibility(obs)
    own = np.diag(cov.shared_views)
    blind = [c for c, n in zip(cov.camera_ids, own, strict=True) if n < min_views]
    if blind:
        detail = ", ".join(f"{c} ({int(own[cov.camera_ids.index(c)])} views)" for c in blind)
        raise DisconnectedGraphError(
            f"target seen in fewer than {min_views} views by {detail}: move the board through "
            f"{'their' if len(blind) > 1 else 'its'} view (near and far, tilted) or drop "
            f"{'them' if len(blind) > 1 else 'it'} from the rig",
            [[c] for c in blind],
        )
    groups = cov.components()
    if len(groups) > 1:
        names = "; ".join("{" + ", ".join(g) + "}" for g in groups)
        raise DisconnectedGraphError(
            f"the cameras form {len(groups)} groups that share no view of the target: {names}. "
            "Hold the board where a camera of one group and a camera of another both see it "
            f"(e.g. between {groups[0][-1]} and {groups[1][0]}), a few times, then solve again",
            groups,
        )
    return cov
