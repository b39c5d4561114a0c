"""What every camera backend delivers: one frame as the host receives it (frozen, shared across threads)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: compared by identity
class FramePacket:
    """One frame from a camera (a real OAK or a simulated one), with both of its timestamps.

    Exactly one colour form is set: raw BGR, JPEG (MJPEG encoder) or an H.265 access unit.
    """

    camera_id: str
    sequence: int  # per pipeline session; restarts at 0 after a reconnect; gaps are drops
    trigger_index: int | None  # FSYNC pulse index (None: free-running, or not yet matched to a pulse)
    device_ts_s: float  # getTimestampDevice(): device clock, seconds
    host_ts_s: float  # getTimestamp(): device clock mapped to the host clock by depthai's clock sync, seconds
    arrival_host_s: float  # host clock when the frame reached the host, seconds
    exposure_us: float
    depth_mm: U16  # (h, w) uint16 millimetres aligned to colour, 0 = no depth
    colour_bgr: U8 | None = None  # (H, W, 3) uint8 BGR
    colour_jpeg: bytes | None = None  # JPEG-encoded colour
    colour_h265: bytes | None = None  # H.265 access unit (needs the stream's earlier units to decode)
    iso: int | None = None
    temperature_c: float | None = None
    session: int = 0  # pipeline session (increments when the device reconnects)
    #: simulated cameras only: the instant the frame shows (frame centre, true rig time)
    t_exposure_mid_true_s: float | None = None
    #: simulated cameras only: full ground-truth timing (rig.sim.timing.FrameTiming)
    gt: Any = None

    def colour(self) -> U8:
        """The colour image as (H, W, 3) uint8 BGR, decoding JPEG if needed."""
        if self.colour_bgr is not None:
            return self.colour_bgr
        if self.colour_jpeg is None:
            raise ValueError(
                f"packet {self.camera_id}#{self.sequence} carries no decodable colour (H.265 or none)"
            )
        img = cv2.imdecode(np.frombuffer(self.colour_jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"packet {self.camera_id}#{self.sequence}: colour JPEG does not decode")
        return np.asarray(img, dtype=np.uint8)
