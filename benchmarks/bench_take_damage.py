"""The corruption campaign: damage a take's files every way a disk, a crash or a person can, then verify and
recover it, and count what was lost against the undamaged file.

    .venv/bin/python benchmarks/run.py take_damage

For each case: does ``verify`` report it (a silent pass is a failure), does ``recover`` keep every intact
frame byte for byte (intact: every message of the frame lies in a chunk the damage did not touch, found with
the mcap library's own reader on the undamaged file), does every lost frame appear as a gap, and does nothing
change outside the take folder. ``tests/capture/test_damage.py`` runs the same cases and asserts the goals.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.stream_reader import StreamReader, breakup_chunk

from capture.errors import TakeFormatError
from capture.manifest import CameraStream, StreamIntrinsics
from capture.reader import Take
from capture.records import FrameRecord
from capture.recover import recover
from capture.verify import verify
from capture.writer import TakeWriter

CAMS = ("cam0", "cam1")
FRAMES = 90  # 3 s at 30 Hz
W, H = 80, 60
N_CHUNKS = 6  # a chunk is closed every 0.5 s of rig time (the first also holds the channel records)


def make_take(
    root: Path, *, crash: bool = False, frames: int = FRAMES, size: tuple[int, int] = (W, H)
) -> Path:
    """A 2-camera take of incompressible depth (so chunks hold real bytes); ``crash``: left as a killed writer
    leaves it (status recording, no summaries)."""
    rng = np.random.default_rng(7)
    w_, h_ = size
    K = [[60.0, 0.0, w_ / 2], [0.0, 60.0, h_ / 2], [0.0, 0.0, 1.0]]
    intr = StreamIntrinsics(width=w_, height=h_, K=K, dist=[0.0] * 5)
    T = np.eye(4).tolist()
    cams = [
        CameraStream(camera_id=c, colour_encoding="jpeg", colour=intr, depth=intr, T_world_cam=T)
        for c in CAMS
    ]
    w = TakeWriter.create(
        root, "take", rig_config={"cameras": [{"id": c, "fps": 30.0} for c in CAMS]}, cameras=cams
    )
    for i in range(frames):
        for k, c in enumerate(CAMS):
            img = np.full((h_, w_, 3), (i * 7 + k * 50) % 255, np.uint8)
            jpg = cv2.imencode(".jpg", img)[1].tobytes()
            t = 10.0 + i / 30.0 + k * 1e-5
            w.write(
                FrameRecord(
                    c, i, 1, i, t, t, t, 8000.0, "jpeg", jpg, rng.integers(0, 9000, (h_, w_), np.uint16)
                )
            )
    if crash:
        w.flush()
        for f in w._files.values():  # the writer process died: files stay without summaries
            f.fh.close()
            f.closed = True
    else:
        w.close()
    return root / "take"


@dataclass(frozen=True, slots=True)
class Layout:
    """Where each chunk of an undamaged camera file lies and which frames (records) have messages in it."""

    chunks: list[tuple[int, int, frozenset[int]]]  # (start, end, records)
    messages: dict[tuple[str, int], bytes]  # (topic, record) -> data
    summary_start: int | None
    size: int


def layout(path: Path) -> Layout:
    """From the mcap library's own stream reader (independent of rigcap's scanner)."""
    chunks: list[tuple[int, int, frozenset[int]]] = []
    messages: dict[tuple[str, int], bytes] = {}
    with path.open("rb") as fh:
        reader = StreamReader(fh, emit_chunks=True)
        stream = reader._stream  # byte count of the records read so far
        channels: dict[int, str] = {}
        start = stream.count
        summary_start = None
        for rec in reader.records:
            end = stream.count
            if type(rec).__name__ == "Chunk":
                recs: set[int] = set()
                for r in breakup_chunk(rec, validate_crc=True):  # type: ignore[arg-type]
                    if type(r).__name__ == "Channel":
                        channels[r.id] = r.topic  # type: ignore[attr-defined]
                    elif type(r).__name__ == "Message":
                        messages[(channels[r.channel_id], r.sequence)] = r.data  # type: ignore[attr-defined]
                        if not channels[r.channel_id].endswith(("/calibration", "/tf")):  # type: ignore[attr-defined]
                            recs.add(r.sequence)  # type: ignore[attr-defined]
                chunks.append((start, end, frozenset(recs)))
            elif type(rec).__name__ == "DataEnd":
                summary_start = end
            start = end
    return Layout(chunks, messages, summary_start, path.stat().st_size)


def intact_frames(lay: Layout, damaged: list[tuple[int, int]]) -> set[int]:
    """Frames none of whose messages lie in a chunk a damaged byte range touches."""
    every = set().union(*(r for _, _, r in lay.chunks))
    hit: set[int] = set()
    for a, b, recs in lay.chunks:
        if any(x < b and a < y for x, y in damaged):
            hit |= recs
    return every - hit


Damage = Callable[[Path, Layout], list[tuple[int, int]]]  # damages the file; returns the byte ranges it hit


def truncate_at(frac_or_chunk: float | int, inside: bool) -> Damage:
    def do(p: Path, lay: Layout) -> list[tuple[int, int]]:
        if isinstance(frac_or_chunk, int):
            a, b, _ = lay.chunks[frac_or_chunk]
            cut = (a + b) // 2 if inside else b
        else:
            cut = int(lay.size * frac_or_chunk)
        with p.open("r+b") as fh:
            fh.truncate(cut)
        return [(cut, lay.size)]

    return do


def flip_at(where: str, chunk: int = 0) -> Damage:
    def do(p: Path, lay: Layout) -> list[tuple[int, int]]:
        a, b, _ = lay.chunks[chunk]
        summary = lay.summary_start or lay.size
        at = {
            "chunk_data": (a + b) // 2,
            "chunk_length": a + 3,
            "chunk_crc": a + 9 + 24 + 1,
            "message_index": b + 12,  # the message index record after the chunk
            "summary": (summary + lay.size) // 2,
            "footer": lay.size - 8 - 20 + 2,  # the footer's summary_start field
            "magic": 2,
        }[where]
        data = bytearray(p.read_bytes())
        data[at] ^= 0x04
        p.write_bytes(bytes(data))
        return [(at, at + 1)]

    return do


def cases() -> list[tuple[str, str, Damage, bool]]:
    """(name, camera, damage, crash-left take)."""
    out: list[tuple[str, str, Damage, bool]] = []
    for k in range(N_CHUNKS):
        out.append((f"truncate at the end of chunk {k}", "cam0", truncate_at(k, inside=False), True))
        out.append((f"truncate inside chunk {k}", "cam0", truncate_at(k, inside=True), True))
    for k in range(N_CHUNKS):
        out.append((f"bit flip in chunk {k}'s data", "cam1", flip_at("chunk_data", k), False))
    for where in ("chunk_length", "chunk_crc", "message_index"):
        out.append((f"bit flip in chunk 3's {where.split('_', 1)[1]}", "cam1", flip_at(where, 3), False))
    out.append(("bit flip in chunk 2 of a crash-left file", "cam0", flip_at("chunk_data", 2), True))
    out.append(
        (
            "bit flip in chunk 0 (the channel records) of a crash-left file",
            "cam1",
            flip_at("chunk_data", 0),
            True,
        )
    )
    for where in ("summary", "footer", "magic"):
        out.append((f"bit flip in the {where}", "cam1", flip_at(where, 0), False))
    out.append(("truncated complete take (summary cut)", "cam1", truncate_at(0.995, inside=True), False))
    return out


def _outside_snapshot(root: Path, take: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
        if p.is_file() and take not in p.parents
    }


def run_case(root: Path, name: str, cam: str, damage: Damage, crash: bool) -> dict[str, Any]:
    """One case on a fresh take under ``root``; the figures the goals are about."""
    take_dir = make_take(root, crash=crash)
    pristine = root / "pristine"
    shutil.copytree(take_dir, pristine)
    (root / "outside").mkdir()
    (root / "outside" / "victim.mcap").write_bytes(b"must not change")
    lay = layout(make_take(root / "ref", crash=False) / f"{cam}.mcap")  # the same bytes, closed
    assert len(lay.chunks) == N_CHUNKS, lay.chunks
    if crash and cam in CAMS:
        lay = Layout([c for c in lay.chunks], lay.messages, None, (take_dir / f"{cam}.mcap").stat().st_size)
    before_outside = _outside_snapshot(root, take_dir)
    hit = damage(take_dir / f"{cam}.mcap", lay)
    expect = intact_frames(lay, hit)
    report = verify(take_dir)
    silent = report.ok
    t0 = time.perf_counter()
    rep = recover(take_dir)
    recover_s = time.perf_counter() - t0
    take = Take.open(take_dir)
    kept = {f.record: f for f in take.frames(cam, decode=False)}
    changed = 0
    for r, f in kept.items():
        meta = json.loads(lay.messages[(f"/{cam}/meta", r)])
        if (
            f.colour_data != _colour_bytes(lay.messages[(f"/{cam}/colour", r)])
            or f.sequence != meta["sequence"]
        ):
            changed += 1
    lost_intact = len(expect - set(kept))
    gaps = sum(g.count for g in take.manifest.drops.gaps if g.camera_id == cam)
    after = verify(take_dir)
    return {
        "case": name,
        "verify_reported": not silent,
        "intact_frames": len(expect),
        "kept": len(kept),
        "intact_lost": lost_intact,
        "kept_with_changed_bytes": changed,
        "lost_in_gaps": gaps,
        "accounted": len(kept) + gaps == FRAMES,
        "verify_after_ok": after.ok,
        "written_outside": _outside_snapshot(root, take_dir) != before_outside,
        "original_kept": any((take_dir / "originals").glob(f"{cam}*.mcap")),
        "nothing_to_do": rep.nothing_to_do,
        "recover_s": round(recover_s, 3),
    }


def _colour_bytes(data: bytes) -> bytes:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    img = CompressedImage()
    img.ParseFromString(data)
    return bytes(img.data)


def hostile_manifests(root: Path) -> list[dict[str, Any]]:
    """take.json missing, garbage, or naming paths outside the take: verify reports, recover refuses, nothing
    outside changes."""
    out = []
    edits: dict[str, Callable[[dict[str, Any]], Any]] = {
        "camera id ../outside/victim": lambda m: m["cameras"][0].update(camera_id="../outside/victim"),
        "camera id /etc/passwd": lambda m: m["cameras"][0].update(camera_id="/etc/passwd"),
        "take id ../x": lambda m: m.update(take_id="../x"),
        "gt folder ../../outside": lambda m: m.update(gt="../../outside"),
    }
    for name, edit in [("missing take.json", None), ("garbage take.json", None), *edits.items()]:
        case = root / name.replace(" ", "_").replace("/", "_")
        take_dir = make_take(case, crash=True)
        (case / "outside").mkdir()
        (case / "outside" / "victim.mcap").write_bytes(b"must not change")
        mf = take_dir / "take.json"
        if name == "missing take.json":
            mf.unlink()
        elif name == "garbage take.json":
            mf.write_bytes(b"\x00{not json")
        else:
            m = json.loads(mf.read_text())
            assert edit is not None
            edit(m)
            mf.write_text(json.dumps(m))
        before = _outside_snapshot(case, take_dir)
        report = verify(take_dir)
        try:
            recover(take_dir)
            refused = ""
        except TakeFormatError as e:
            refused = str(e)
        out.append({
            "case": name,
            "verify_reported": not report.ok,
            "recover_refused": bool(refused),
            "message": (refused or "; ".join(report.problems))[:400],
            "written_outside": _outside_snapshot(case, take_dir) != before,
        })  # fmt: skip
    return out


def throughput(root: Path, repeats: int = 3) -> dict[str, Any]:
    """Verify and recover speed on a take, against the mcap library's own reader checking every chunk's CRC
    (``make_reader(validate_crcs=True)``, every message) in the same run."""
    from mcap.reader import make_reader

    big = {"frames": 150, "size": (320, 200)}  # 5 s at 30 Hz, 128 kB of incompressible depth per frame
    take_dir = make_take(root, crash=False, **big)  # type: ignore[arg-type]
    size = sum(p.stat().st_size for p in take_dir.glob("*.mcap"))

    def library() -> None:
        for p in take_dir.glob("*.mcap"):
            with p.open("rb") as fh:
                for _ in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                    pass

    def best(fn: Callable[[], Any]) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    t_lib = best(library)
    t_verify = best(lambda: verify(take_dir))
    crashed = make_take(root / "crashed", crash=True, **big)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    recover(crashed)
    t_recover = time.perf_counter() - t0
    return {
        "take_mb": round(size / 1e6, 2),
        "mcap_reader_crc_mb_s": round(size / 1e6 / t_lib, 1),
        "verify_mb_s": round(size / 1e6 / t_verify, 1),
        "verify_vs_mcap_reader": round(t_verify / t_lib, 2),
        "recover_crash_left_mb_s": round(size / 1e6 / t_recover, 1),
    }


def run() -> dict[str, Any]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        speed = throughput(Path(tmp) / "speed")
        for i, (name, cam, damage, crash) in enumerate(cases()):
            rows.append(run_case(Path(tmp) / f"c{i}", name, cam, damage, crash))
        hostile = hostile_manifests(Path(tmp) / "hostile")
    return {
        "cases": len(rows) + len(hostile),
        "silent_passes": sum(not r["verify_reported"] for r in rows)
        + sum(not r["verify_reported"] for r in hostile),
        "intact_frames": sum(r["intact_frames"] for r in rows),
        "intact_frames_lost": sum(r["intact_lost"] for r in rows),
        "kept_with_changed_bytes": sum(r["kept_with_changed_bytes"] for r in rows),
        "writes_outside": sum(r["written_outside"] for r in rows)
        + sum(r["written_outside"] for r in hostile),
        "unaccounted": sum(not r["accounted"] for r in rows),
        "verify_fails_after_recover": sum(not r["verify_after_ok"] for r in rows),
        "recover_s_max": max(r["recover_s"] for r in rows),
        "speed": speed,
        "damage": rows,
        "hostile_manifests": hostile,
    }
