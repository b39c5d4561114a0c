"""Plain messages of the capture layer (no rig types: capture never imports ``rig``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

ColourFormat = Literal["jpeg", "h265"]


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One camera frame as handed to :class:`capture.writer.TakeWriter`.

    Times are seconds; ``rig_ts_s`` is on the rig's common clock (it becomes the MCAP log time).
    """

    camera_id: str
    sequence: int
    session: int
    trigger_index: int | None
    device_ts_s: float
    host_ts_s: float
    rig_ts_s: float
    exposure_us: float | None
    colour_format: ColourFormat
    colour_data: bytes  # encoded JPEG image or one H.265 access unit
    depth_mm: npt.NDArray[np.uint16] | None  # (H, W) uint16, millimetres, 0 = no depth
    iso: int | None = None
    temperature_c: float | None = None


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame read back from a take by :class:`capture.reader.Take`."""

    camera_id: str
    sequence: int
    session: int
    trigger_index: int | None
    device_ts_s: float
    host_ts_s: float
    rig_ts_s: float
    exposure_us: float | None
    iso: int | None
    temperature_c: float | None
    log_time_ns: int
    colour_format: ColourFormat
    colour_data: bytes  # as stored (encoded)
    colour_bgr: npt.NDArray[np.uint8] | None  # (H, W, 3) decoded JPEG; None for h265 (not decoded here)
    depth_mm: npt.NDArray[np.uint16] | None  # (H, W) uint16 millimetres
    record: int = -1  # the frame's number in its MCAP file (the MCAP message sequence; what index.json names)

    @property
    def colour_decoded(self) -> bool:
        return self.colour_bgr is not None
