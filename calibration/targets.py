"""Calibration targets: Kalibr AprilGrids and OpenCV ChArUco boards, with exact geometry and printed pattern.

Each target is a frozen pydantic model (a discriminated union on ``kind``) that knows
- the id and board-frame position (metres, z = 0) of every detectable corner,
- the board outline including its white margin,
- the printed pattern, exactly: ``sample(xy)`` evaluates it at any board point (what the simulator uses) and
  ``render_texture(ppm)`` rasterises it as a front view (what a printer would get).

Board frames are those of the tools the boards come from, so results compare directly with them:

- AprilGrid (Kalibr): origin at the outer corner of tag 0's black square, which is printed at the bottom left;
  x along the tag columns (right), y along the tag rows (up), z out of the printed face towards the viewer.
  Tag ``code_offset + row * tag_cols + col`` sits at (col, row). Corner ids are ``tag_id * 4 + k`` with k the
  index of the corner as OpenCV 5's aruco detector reports it (verified on a real Kalibr print, EuRoC): on the
  board, k = 0, 1, 2, 3 are the tag's bottom-right, bottom-left, top-left, top-right corners (Kalibr prints its
  tags rotated by 180 degrees relative to OpenCV's canonical marker image).
- ChArUco (OpenCV >= 4.6 ``CharucoBoard``): origin at the top-left outer corner of the chessboard, x along the
  square columns (right), y along the square rows (down), z into the board (away from the viewer). Corner
  ``row * (squares_x - 1) + col`` is the inner chessboard corner at ((col + 1) * s, (row + 1) * s).

``R_board_face`` gives the rotation from a viewer-facing frame (x right, y up, z out of the print) into the
board frame, so a simulator can orient either kind the same way.

Reading and writing target files (our yaml, Kalibr's) lives in ``calibration.target_io``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Annotated, Any, ClassVar, Literal

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator, model_validator

from calibration.errors import TargetError

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
U8 = npt.NDArray[np.uint8]

#: Names of OpenCV's predefined aruco dictionaries (``cv2.aruco.DICT_*``).
ARUCO_DICTIONARIES: tuple[str, ...] = tuple(
    sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))
)


@functools.lru_cache(maxsize=32)
def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """OpenCV's predefined dictionary by name (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``...)."""
    if name not in ARUCO_DICTIONARIES:
        raise TargetError(f"unknown aruco dictionary '{name}'; valid names: {', '.join(ARUCO_DICTIONARIES)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def _dictionary_size(name: str) -> int:
    return int(aruco_dictionary(name).bytesList.shape[0])


def _marker_cells(dictionary: str, ids: npt.ArrayLike, border_bits: int) -> npt.NDArray[np.bool_]:
    """Canonical marker images (M, n, n) as True = white, one cell per bit (n = marker size + 2 * border)."""
    d = aruco_dictionary(dictionary)
    n = int(d.markerSize) + 2 * border_bits
    cells = [cv2.aruco.generateImageMarker(d, int(i), n, borderBits=border_bits) > 127 for i in np.ravel(ids)]
    return np.asarray(cells, dtype=bool).reshape(-1, n, n)


_MEMO: dict[tuple[Any, str], object] = {}


def _memo(target: BaseModel, name: str, compute: Callable[[], object]) -> object:
    """Derived arrays of a target, computed once per distinct target.

    Kept outside the model: pydantic compares models through their ``__dict__``, where arrays cannot be
    compared, and frozen targets are hashable by value, so equal targets share their arrays.
    """
    key = (target, name)
    value = _MEMO.get(key)
    if value is None:
        if len(_MEMO) > 256:
            _MEMO.clear()
        value = _MEMO[key] = compute()
    return value


class _TargetBase(BaseModel):
    """What every target provides; subclasses define the layout."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: True when the board frame's y axis points up on the printed face (Kalibr), False when down (OpenCV).
    _y_up: ClassVar[bool] = True

    # -- geometry (subclasses) ----------------------------------------------------------------------------
    @property
    def corner_ids(self) -> I32:
        """Ids (N,) of every detectable corner, ascending."""
        return self._geometry[0]

    @property
    def corner_points_m(self) -> F64:
        """Board-frame positions (N, 3) of the corners in ``corner_ids`` order (z = 0)."""
        return self._geometry[1]

    @property
    def n_corners(self) -> int:
        return int(self.corner_ids.shape[0])

    @property
    def _geometry(self) -> tuple[I32, F64]:
        return _memo(self, "geometry", self._sorted_geometry)  # type: ignore[return-value]

    def _sorted_geometry(self) -> tuple[I32, F64]:
        ids, pts = self._compute_geometry()
        order = np.argsort(ids, kind="stable")
        ids, pts = ids[order].astype(np.int32), pts[order].astype(np.float64)
        ids.flags.writeable = False
        pts.flags.writeable = False
        return ids, pts

    def board_points(self, ids: npt.ArrayLike) -> F64:
        """Board-frame positions (N, 3) of the corners with the given ids; TargetError for an unknown id."""
        ids_arr = np.asarray(ids, dtype=np.int64).ravel()
        known = self.corner_ids
        rows = np.clip(np.searchsorted(known, ids_arr), 0, len(known) - 1)
        bad = known[rows] != ids_arr
        if np.any(bad):
            raise TargetError(
                f"corner id {int(ids_arr[bad][0])} is not on this {type(self).__name__} "
                f"(ids {int(known[0])}..{int(known[-1])})"
            )
        return np.asarray(self.corner_points_m[rows], dtype=np.float64).reshape(-1, 3)

    def _compute_geometry(self) -> tuple[I32, F64]:
        raise NotImplementedError

    @property
    def outline_m(self) -> tuple[float, float, float, float]:
        """Board extent including the margin, board frame: (x_min, y_min, x_max, y_max), metres."""
        raise NotImplementedError

    @property
    def size_m(self) -> tuple[float, float]:
        """Board width (along x) and height (along y) including the margin, metres."""
        x0, y0, x1, y1 = self.outline_m
        return x1 - x0, y1 - y0

    @property
    def centre_m(self) -> F64:
        """Centre of the outline in the board frame (3,)."""
        x0, y0, x1, y1 = self.outline_m
        return np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0])

    @property
    def R_board_face(self) -> F64:
        """Rotation (3, 3) from the viewer-facing frame (x right, y up, z out of the print) to the board frame."""
        return np.eye(3) if self._y_up else np.diag([1.0, -1.0, -1.0])

    # -- printed pattern ----------------------------------------------------------------------------------
    def sample(self, points_board_xy_m: npt.ArrayLike) -> F64:
        """Printed intensity (K,) in [0, 1] (0 = ink, 1 = paper) at board points (K, 2) or (K, 3), metres.

        Exact: no filtering. Points beyond the outline read as the margin (paper; ink on an inverted board).
        """
        p = np.asarray(points_board_xy_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise TargetError(f"sample() needs board points of shape (K, 2) or (K, 3), got {p.shape}")
        return self._sample_xy(p[:, 0], p[:, 1])

    def _sample_xy(self, x: F64, y: F64) -> F64:
        raise NotImplementedError

    def texture_shape(self, pixels_per_metre: float) -> tuple[int, int]:
        """(H, W) of ``render_texture`` at this resolution."""
        w, h = self.size_m
        return max(1, round(h * pixels_per_metre)), max(1, round(w * pixels_per_metre))

    def texture_pixels(self, points_board_m: npt.ArrayLike, pixels_per_metre: float) -> F64:
        """Where board points (N, 2|3) fall in ``render_texture`` (N, 2): (u, v), pixel centres at integers."""
        p = np.asarray(points_board_m, dtype=np.float64)
        x0, y0, _x1, y1 = self.outline_m
        u = (p[:, 0] - x0) * pixels_per_metre - 0.5
        v = ((y1 - p[:, 1]) if self._y_up else (p[:, 1] - y0)) * pixels_per_metre - 0.5
        return np.stack([u, v], axis=1)

    def render_texture(self, pixels_per_metre: float, supersample: int = 4) -> U8:
        """The printed board seen from the front (H, W) uint8, each pixel the mean of supersample^2 samples."""
        if pixels_per_metre <= 0 or supersample < 1:
            raise TargetError("render_texture needs pixels_per_metre > 0 and supersample >= 1")
        h, w = self.texture_shape(pixels_per_metre)
        x0, y0, _x1, y1 = self.outline_m
        offsets = (np.arange(supersample) + 0.5) / supersample
        xs = x0 + (np.arange(w)[:, None] + offsets[None, :]).ravel() / pixels_per_metre  # (W * s,)
        out = np.empty((h, w), dtype=np.uint8)
        rows_per_block = max(1, 2_000_000 // max(1, xs.size * supersample))
        for r0 in range(0, h, rows_per_block):
            r1 = min(h, r0 + rows_per_block)
            d = (np.arange(r0, r1)[:, None] + offsets[None, :]).ravel() / pixels_per_metre
            ys = (y1 - d) if self._y_up else (y0 + d)
            gx, gy = np.meshgrid(xs, ys)
            val = self._sample_xy(gx.ravel(), gy.ravel()).reshape(r1 - r0, supersample, w, supersample)
            out[r0:r1] = np.round(255.0 * val.mean(axis=(1, 3))).astype(np.uint8)
        return out


class AprilGridTarget(_TargetBase):
    """A Kalibr AprilGrid: tag36h11 tags with a 2-bit black border and black squares at every tag corner."""

    kind: Literal["aprilgrid"] = Field("aprilgrid", description="Target type discriminator.")
    tag_cols: int = Field(..., ge=1, description="Number of tags along x (Kalibr tagCols).")
    tag_rows: int = Field(..., ge=1, description="Number of tags along y (Kalibr tagRows).")
    tag_size_m: float = Field(..., gt=0, description="Edge of a tag's black square, metres (Kalibr tagSize).")
    tag_spacing: float = Field(
        ..., gt=0, le=1.0, description="Gap between tags as a fraction of tag_size_m (Kalibr tagSpacing)."
    )
    tag_family: Literal["tag36h11"] = Field(
        "tag36h11", description="AprilTag family (Kalibr prints tag36h11)."
    )
    border_bits: Literal[1, 2] = Field(2, description="Black border width in bits; Kalibr prints 2.")
    code_offset: int = Field(0, ge=0, description="Id of the first tag (Kalibr codeOffset).")
    margin_m: float = Field(
        0.02, ge=0, description="White paper beyond the outermost corner squares, metres."
    )

    _y_up: ClassVar[bool] = True

    @model_validator(mode="after")
    def _enough_tags(self) -> AprilGridTarget:
        n = _dictionary_size(self.dictionary)
        if self.code_offset + self.n_tags > n:
            raise ValueError(
                f"{self.n_tags} tags from id {self.code_offset} need ids up to {self.code_offset + self.n_tags - 1}, "
                f"but {self.tag_family} has only {n} tags: use fewer tags or a smaller code_offset"
            )
        return self

    @property
    def dictionary(self) -> str:
        """OpenCV dictionary holding the tag family."""
        return "DICT_APRILTAG_36h11"

    @property
    def smallest_feature_m(self) -> float:
        """Edge of one tag bit, metres: what must stay a few pixels wide for the tags to decode."""
        return self.tag_size_m / (int(aruco_dictionary(self.dictionary).markerSize) + 2 * self.border_bits)

    @property
    def n_tags(self) -> int:
        return self.tag_cols * self.tag_rows

    @property
    def tag_ids(self) -> I32:
        """Tag ids (tag_rows * tag_cols,), row-major from the bottom-left tag."""
        return (self.code_offset + np.arange(self.n_tags)).astype(np.int32)

    @property
    def gap_m(self) -> float:
        return self.tag_size_m * self.tag_spacing

    @property
    def pitch_m(self) -> float:
        return self.tag_size_m * (1.0 + self.tag_spacing)

    @property
    def outline_m(self) -> tuple[float, float, float, float]:
        e = self.gap_m + self.margin_m
        return (
            -e,
            -e,
            self.tag_cols * self.pitch_m + self.margin_m,
            self.tag_rows * self.pitch_m + self.margin_m,
        )

    #: Corner k of a tag as OpenCV reports it, in units of tag_size from the tag's bottom-left corner.
    CORNER_OFFSETS: ClassVar[tuple[tuple[float, float], ...]] = (
        (1.0, 0.0),
        (0.0, 0.0),
        (0.0, 1.0),
        (1.0, 1.0),
    )

    def _compute_geometry(self) -> tuple[I32, F64]:
        index = np.arange(self.n_tags)
        col, row = index % self.tag_cols, index // self.tag_cols
        origin = np.stack([col, row], axis=1) * self.pitch_m  # (T, 2) bottom-left of each tag
        offs = np.asarray(self.CORNER_OFFSETS) * self.tag_size_m  # (4, 2)
        xy = (origin[:, None, :] + offs[None, :, :]).reshape(-1, 2)
        ids = (self.tag_ids[:, None] * 4 + np.arange(4)[None, :]).ravel()
        return ids.astype(np.int32), np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1)

    @property
    def _cells(self) -> npt.NDArray[np.bool_]:
        return _memo(self, "cells", lambda: _marker_cells(self.dictionary, self.tag_ids, self.border_bits))  # type: ignore[return-value]

    def _sample_xy(self, x: F64, y: F64) -> F64:
        s, pitch = self.tag_size_m, self.pitch_m
        col, row = np.floor(x / pitch).astype(np.int64), np.floor(y / pitch).astype(np.int64)
        lx, ly = x - col * pitch, y - row * pitch
        in_x, in_y = lx < s, ly < s
        in_grid_x = (col >= 0) & (col < self.tag_cols)
        in_grid_y = (row >= 0) & (row < self.tag_rows)
        value = np.ones(x.shape, dtype=np.float64)
        # Black squares fill every gap crossing next to a tag (Kalibr's "symmetric corners").
        corner_sq = ~in_x & ~in_y & (col >= -1) & (col < self.tag_cols) & (row >= -1) & (row < self.tag_rows)
        value[corner_sq] = 0.0
        tag = in_x & in_y & in_grid_x & in_grid_y
        if np.any(tag):
            n = self._cells.shape[1]
            t = (row[tag] * self.tag_cols + col[tag]).astype(np.int64)
            # Kalibr's print is OpenCV's canonical image turned by 180 degrees (y up on the board).
            u = np.clip(np.floor((s - lx[tag]) / s * n).astype(np.int64), 0, n - 1)
            v = np.clip(np.floor(ly[tag] / s * n).astype(np.int64), 0, n - 1)
            value[tag] = self._cells[t, v, u]
        return value

    def to_kalibr(self) -> dict[str, Any]:
        """Kalibr's target yaml content for this grid (tag border and margin are implicit there)."""
        return {
            "target_type": "aprilgrid",
            "tagCols": self.tag_cols,
            "tagRows": self.tag_rows,
            "tagSize": self.tag_size_m,
            "tagSpacing": self.tag_spacing,
            "codeOffset": self.code_offset,
        }


class CharucoTarget(_TargetBase):
    """An OpenCV ChArUco board: a chessboard with aruco markers (1-bit border) in its white squares."""

    kind: Literal["charuco"] = Field("charuco", description="Target type discriminator.")
    squares_x: int = Field(..., ge=2, description="Number of chessboard squares along x (columns).")
    squares_y: int = Field(..., ge=2, description="Number of chessboard squares along y (rows).")
    square_size_m: float = Field(..., gt=0, description="Edge of a chessboard square, metres.")
    marker_size_m: float = Field(
        ..., gt=0, description="Edge of an aruco marker (black border included), metres."
    )
    dictionary: str = Field(
        ..., description="OpenCV aruco dictionary name, e.g. DICT_4X4_50 or DICT_4X4_1000."
    )
    legacy_pattern: bool = Field(
        False,
        description="Layout of OpenCV < 4.6 (differs only with an even number of rows): setLegacyPattern(True).",
    )
    inverted: bool = Field(False, description="Printed with ink and paper swapped (white markers on black).")
    first_marker_id: int = Field(0, ge=0, description="Id of the first marker (row-major from the top left).")
    margin_m: float = Field(0.01, ge=0, description="Paper beyond the chessboard's outer edge, metres.")

    _y_up: ClassVar[bool] = False

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v: str) -> str:
        if v not in ARUCO_DICTIONARIES:
            raise ValueError(f"unknown aruco dictionary '{v}'; valid names: {', '.join(ARUCO_DICTIONARIES)}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> CharucoTarget:
        if self.marker_size_m >= self.square_size_m:
            raise ValueError(
                f"marker_size_m ({self.marker_size_m}) must be smaller than square_size_m ({self.square_size_m})"
            )
        n = _dictionary_size(self.dictionary)
        if self.first_marker_id + self.n_markers > n:
            raise ValueError(
                f"a {self.squares_x}x{self.squares_y} board needs {self.n_markers} markers from id "
                f"{self.first_marker_id}, but {self.dictionary} has {n}: pick a larger dictionary"
            )
        return self

    @property
    def smallest_feature_m(self) -> float:
        """Edge of one marker bit, metres: what must stay a few pixels wide for the markers to decode."""
        return self.marker_size_m / (int(aruco_dictionary(self.dictionary).markerSize) + 2)

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def outline_m(self) -> tuple[float, float, float, float]:
        m = self.margin_m
        return -m, -m, self.squares_x * self.square_size_m + m, self.squares_y * self.square_size_m + m

    @property
    def marker_square_ids(self) -> I32:
        """(squares_y, squares_x) marker id in each square, -1 for the black squares (OpenCV's layout)."""
        return _memo(self, "squares", self._square_ids)  # type: ignore[return-value]

    def _square_ids(self) -> I32:
        yy, xx = np.mgrid[0 : self.squares_y, 0 : self.squares_x]
        parity = 0 if (self.legacy_pattern and self.squares_y % 2 == 0) else 1
        has_marker = (xx + yy) % 2 == parity
        ids = np.full(has_marker.shape, -1, dtype=np.int32)
        ids[has_marker] = self.first_marker_id + np.arange(int(has_marker.sum()))
        ids.flags.writeable = False
        return ids

    def marker_corners_m(self) -> tuple[I32, F64]:
        """Marker ids (M,) and their corners (M, 4, 3), as ``CharucoBoard.getObjPoints`` orders them."""
        rows, cols = np.nonzero(self.marker_square_ids >= 0)
        ids = self.marker_square_ids[rows, cols]
        d = (self.square_size_m - self.marker_size_m) / 2.0
        ml = self.marker_size_m
        tl = np.stack([cols * self.square_size_m + d, rows * self.square_size_m + d], axis=1)
        offs = np.array([[0.0, 0.0], [ml, 0.0], [ml, ml], [0.0, ml]])
        xy = tl[:, None, :] + offs[None]
        return ids.astype(np.int32), np.concatenate([xy, np.zeros((*xy.shape[:2], 1))], axis=2)

    def _compute_geometry(self) -> tuple[I32, F64]:
        nx, ny = self.squares_x - 1, self.squares_y - 1
        ids = np.arange(nx * ny)
        xy = np.stack([(ids % nx + 1), (ids // nx + 1)], axis=1) * self.square_size_m
        return ids.astype(np.int32), np.concatenate([xy, np.zeros((ids.size, 1))], axis=1)

    @property
    def _cells(self) -> npt.NDArray[np.bool_]:
        ids = np.sort(self.marker_square_ids[self.marker_square_ids >= 0])
        return _memo(self, "cells", lambda: _marker_cells(self.dictionary, ids, 1))  # type: ignore[return-value]

    def _sample_xy(self, x: F64, y: F64) -> F64:
        sq = self.square_size_m
        col, row = np.floor(x / sq).astype(np.int64), np.floor(y / sq).astype(np.int64)
        inside = (col >= 0) & (col < self.squares_x) & (row >= 0) & (row < self.squares_y)
        value = np.ones(x.shape, dtype=np.float64)
        c, r = col[inside], row[inside]
        marker = self.marker_square_ids[r, c]
        v_in = np.where(marker >= 0, 1.0, 0.0)  # white squares carry the markers
        d = (sq - self.marker_size_m) / 2.0
        mx = (x[inside] - c * sq - d) / self.marker_size_m
        my = (y[inside] - r * sq - d) / self.marker_size_m
        in_marker = (marker >= 0) & (mx >= 0) & (mx < 1) & (my >= 0) & (my < 1)
        if np.any(in_marker):
            n = self._cells.shape[1]
            u = np.clip(np.floor(mx[in_marker] * n).astype(np.int64), 0, n - 1)
            v = np.clip(np.floor(my[in_marker] * n).astype(np.int64), 0, n - 1)
            v_in[in_marker] = self._cells[marker[in_marker] - self.first_marker_id, v, u]
        value[inside] = v_in
        return 1.0 - value if self.inverted else value

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        """The equivalent ``cv2.aruco.CharucoBoard`` (legacy pattern and marker ids applied)."""
        ids = np.arange(self.first_marker_id, self.first_marker_id + self.n_markers, dtype=np.int32)
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y),
            self.square_size_m,
            self.marker_size_m,
            aruco_dictionary(self.dictionary),
            ids,
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board


Target = Annotated[AprilGridTarget | CharucoTarget, Field(discriminator="kind")]
TARGET_ADAPTER: TypeAdapter[AprilGridTarget | CharucoTarget] = TypeAdapter(Target)
