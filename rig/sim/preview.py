"""Contact sheets and ground truth on disk, so a person can look at the simulated stage."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import open3d as o3d

from capture.manifest import atomic_write_bytes
from rig.sim.scene import MeshFrame
from rig.sim.sensor import U8
from rig.sim.world import FrameSetTruth, SensorFrame, World

log = logging.getLogger(__name__)

TILE_W, TILE_H = 480, 300


def colourise_depth(depth_mm: npt.NDArray[np.uint16], max_mm: float = 6000.0) -> U8:
    """Depth (mm) as a TURBO colour map, black where invalid."""
    scaled = np.clip(depth_mm.astype(np.float32) * (255.0 / max_mm), 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    out[depth_mm == 0] = 0
    return np.asarray(out, dtype=np.uint8)


def _label(img: U8, text: str) -> U8:
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def contact_sheet(frames: Mapping[str, SensorFrame], columns: int = 2) -> U8:
    """All cameras of one instant: colour and depth side by side, two cameras per row."""
    tiles = []
    for cam_id, f in frames.items():
        colour = np.asarray(
            cv2.resize(f.colour_bgr, (TILE_W, TILE_H), interpolation=cv2.INTER_AREA), np.uint8
        )
        if f.depth_mm is not None:
            depth = np.asarray(
                cv2.resize(colourise_depth(f.depth_mm), (TILE_W, TILE_H), interpolation=cv2.INTER_NEAREST),
                np.uint8,
            )
        else:
            depth = np.zeros_like(colour)
        tiles.append(np.hstack([_label(colour, f"{cam_id} colour"), _label(depth, f"{cam_id} depth")]))
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + columns]) for i in range(0, len(tiles), columns)]
    return np.asarray(np.vstack(rows), dtype=np.uint8)


def vertex_colours(mesh: MeshFrame) -> npt.NDArray[np.float32]:
    """Albedo at every vertex (N, 3), evaluated through the mesh's own albedo function."""
    n_vertices = mesh.vertices_m.shape[0]
    corner_uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    flat = mesh.triangles.ravel()
    first = np.full(n_vertices, -1, dtype=np.int64)
    first[flat[::-1]] = np.arange(flat.size - 1, -1, -1)  # first occurrence of each vertex
    colours = np.full((n_vertices, 3), 0.5, dtype=np.float32)
    used = first >= 0
    slots = first[used]
    colours[used] = mesh.albedo((slots // 3).astype(np.int32), corner_uv[slots % 3])
    return colours


def merged_mesh(meshes: Sequence[MeshFrame]) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh()
    offset = 0
    verts, tris, cols = [], [], []
    for m in meshes:
        verts.append(m.vertices_m.astype(np.float64))
        tris.append(m.triangles.astype(np.int32) + offset)
        cols.append(np.clip(vertex_colours(m), 0, 1).astype(np.float64))
        offset += m.vertices_m.shape[0]
    if verts:
        out.vertices = o3d.utility.Vector3dVector(np.concatenate(verts))
        out.triangles = o3d.utility.Vector3iVector(np.concatenate(tris))
        out.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cols))
    return out


def write_json_atomic(path: Path, data: object) -> None:
    """JSON written atomically (temp file, fsync, rename) through capture's writer helper."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(data, indent=2).encode("utf-8"))


def truth_dict(truth: FrameSetTruth, frame_index: int) -> dict[str, object]:
    return {
        "frame": frame_index,
        "t_s": truth.t_s,
        "subject_meshes": [m.name for m in truth.subject_meshes],
        "subject_mesh_file": f"subject_{frame_index:04d}.ply" if truth.subject_meshes else None,
        "targets": {
            name: {
                "T_world_board": truth.target_poses[name].tolist(),
                "corner_ids": truth.target_corners_world[name][0].tolist()
                if name in truth.target_corners_world
                else [],
                "corners_world_m": truth.target_corners_world[name][1].tolist()
                if name in truth.target_corners_world
                else [],
            }
            for name in truth.target_poses
        },
    }


def write_preview(
    world: World, out_dir: Path, frames: int, fps: float, start_s: float = 0.0, on_frame: object = None
) -> list[Path]:
    """Renders ``frames`` instants at ``fps`` and writes contact sheets plus ground truth; returns the sheets."""
    out_dir.mkdir(parents=True, exist_ok=True)
    gt_dir = out_dir / "gt"
    gt_dir.mkdir(exist_ok=True)
    write_json_atomic(gt_dir / "cameras.json", {"cameras": [c.gt_dict() for c in world.cameras]})
    sheets = []
    for i in range(frames):
        t = start_s + i / fps
        sensor_frames, truth = world.render(t)
        sheet = out_dir / f"sheet_{i:04d}.png"
        if not cv2.imwrite(str(sheet), contact_sheet(sensor_frames)):
            raise OSError(f"could not write {sheet}")
        sheets.append(sheet)
        if truth.subject_meshes:
            o3d.io.write_triangle_mesh(gt_dir / f"subject_{i:04d}.ply", merged_mesh(truth.subject_meshes))
        write_json_atomic(gt_dir / f"frame_{i:04d}.json", truth_dict(truth, i))
        if callable(on_frame):
            on_frame(i)
        log.debug("preview frame %d at t=%.3f s written", i, t)
    return sheets
