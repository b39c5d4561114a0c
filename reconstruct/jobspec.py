"""Job specs, presets, the job manifest (``job.json``) and the job folder's lock of :mod:`reconstruct.jobs`."""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from capture.manifest import atomic_write_bytes
from reconstruct.errors import JobError, JobFolderInUse
from reconstruct.methods import get_method, validate_params

JOB_FORMAT_VERSION = 1
MANIFEST_NAME = "job.json"
LOCK_NAME = ".job.lock"

Executor = Literal["local", "ray"]
MeshFormat = Literal["ply", "obj", "glb"]
FrameStatus = Literal["pending", "done", "failed"]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class JobSpec(_Frozen):
    """One reconstruction job: one take, one method, a frame range, parameters, an output folder."""

    take: Path = Field(description="take folder (<takes>/<take_id>); workers must see it at the same path")
    out: Path = Field(description="job folder for outputs and the manifest (job.json)")
    method: str = Field("tsdf", description="reconstruction method (see reconstruct.methods.METHODS)")
    frames: str | None = Field(
        None, description="trigger indices 'A:B' (A <= i < B; either end may be left out) or 'N'; None = all"
    )
    params: dict[str, Any] = Field(default_factory=dict, description="method parameters (validated by it)")
    calib: str = Field(
        "take", description="camera calibration: 'take' (the manifest), 'gt' (simulated takes) or a file"
    )
    background: Path | None = Field(
        None, description="empty-stage take (or a background .npz) for background removal; None = none"
    )
    mesh_format: MeshFormat = Field("ply", description="mesh file format: ply, obj or glb (glTF binary)")
    evaluate: bool = Field(False, description="compute metrics against the take's ground truth per frame")
    executor: Executor = Field("local", description="local (process pool) or ray (a Ray cluster)")
    workers: int = Field(0, ge=0, le=256, description="local worker processes (0 = one per CPU)")
    ray_address: str | None = Field(None, description="Ray cluster address (host:port) for executor ray")


class BatchSpec(_Frozen):
    """A job spec file: several takes with the same method and parameters; each take gets ``out/<take_id>``
    (a single take uses ``out`` itself)."""

    takes: list[Path] = Field(min_length=1, description="take folders")
    out: Path = Field(description="output folder")
    method: str = Field("tsdf", description="reconstruction method")
    frames: str | None = Field(None, description="trigger indices 'A:B' or 'N'; None = all")
    params: dict[str, Any] = Field(default_factory=dict, description="method parameters")
    calib: str = Field("take", description="'take', 'gt' or a calibration file")
    background: Path | None = Field(None, description="empty-stage take or background .npz")
    mesh_format: MeshFormat = Field("ply", description="mesh file format")
    evaluate: bool = Field(False, description="metrics against ground truth per frame")
    executor: Executor = Field("local", description="local or ray")
    workers: int = Field(0, ge=0, le=256, description="local worker processes (0 = one per CPU)")
    ray_address: str | None = Field(None, description="Ray cluster address")

    def jobs(self) -> list[JobSpec]:
        common = self.model_dump(exclude={"takes", "out"})
        if len(self.takes) == 1:
            return [JobSpec(take=self.takes[0], out=self.out, **common)]
        return [JobSpec(take=t, out=self.out / Path(t).name, **common) for t in self.takes]


class JobPreset(_Frozen):
    """A reconstruction preset (``configs/reconstruct/*.yaml``): a method and its parameters."""

    kind: Literal["reconstruct-preset"] = Field("reconstruct-preset", description="file kind")
    description: str = Field("", description="what the preset is for")
    method: str = Field("tsdf", description="reconstruction method")
    params: dict[str, Any] = Field(default_factory=dict, description="method parameters")
    mesh_format: MeshFormat = Field("ply", description="mesh file format")


OTHER_KINDS = {
    "pifu-training": "a PIFu training config (rig pifu train --config FILE)",
    "pifu-data": "a PIFu dataset config (rig pifu data --config FILE)",
}


def load_yaml_model(model: type[BaseModel], path: Path) -> Any:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise JobError(f"cannot read {path}: {e}") from e
    except yaml.YAMLError as e:
        raise JobError(f"{path} is not valid YAML: {e}") from e
    kind = data.get("kind") if isinstance(data, dict) else None
    if kind in OTHER_KINDS:
        raise JobError(f"{path} is {OTHER_KINDS[kind]}, not a reconstruction preset or job spec")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        fields = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise JobError(f"{path}: {fields}") from e


def load_preset(path: Path) -> JobPreset:
    """A reconstruction preset file, with its parameters validated by its method."""
    preset: JobPreset = load_yaml_model(JobPreset, path)
    try:
        validate_params(get_method(preset.method), preset.params)
    except JobError as e:
        raise JobError(f"{path}: {e}") from e
    return preset


class ResolvedJob(_Frozen):
    """Everything a worker needs for a frame (absolute paths, validated parameters, method context)."""

    take: str
    out: str
    method: str
    calib: str
    background: str | None
    mesh_format: MeshFormat
    evaluate: bool
    params: dict[str, Any]
    context: dict[str, Any]


class FrameRecord(BaseModel):
    """One trigger index of the job."""

    model_config = ConfigDict(extra="forbid")

    trigger_index: int = Field(description="trigger index in the take")
    status: FrameStatus = Field("pending", description="pending, done or failed")
    outputs: dict[str, str] = Field(default_factory=dict, description="output files, relative to the job")
    timings_s: dict[str, float] = Field(default_factory=dict, description="per-stage seconds")
    stats: dict[str, Any] = Field(default_factory=dict, description="method statistics (triangles ...)")
    metrics: dict[str, Any] | None = Field(None, description="figures against ground truth (rig eval)")
    error: str | None = Field(None, description="why the frame failed")
    traceback: str | None = Field(None, description="traceback of an unexpected failure (a bug)")
    worker: str = Field("", description="host:pid that ran it")
    finished: datetime | None = Field(None, description="when it finished (UTC)")
    attempts: int = Field(0, description="how many times it ran")


class JobManifest(BaseModel):
    """Contents of ``job.json``."""

    model_config = ConfigDict(extra="forbid")

    format_version: int = Field(JOB_FORMAT_VERSION, description="job manifest format version")
    take_id: str = Field(description="id of the take")
    spec: dict[str, Any] = Field(description="the job spec as given (JSON)")
    params: dict[str, Any] = Field(description="method parameters, validated and completed")
    context: dict[str, Any] = Field(default_factory=dict, description="what the method prepared once")
    status: Literal["running", "complete", "partial", "cancelled"] = Field(description="job status")
    created: datetime = Field(description="when the job folder was created (UTC)")
    updated: datetime = Field(description="last manifest write (UTC)")
    software: dict[str, str] = Field(default_factory=dict, description="software versions")
    frames: dict[str, FrameRecord] = Field(default_factory=dict, description="per trigger index")
    summary: dict[str, Any] = Field(default_factory=dict, description="counts, throughput, mean timings")
    evaluation: dict[str, Any] | None = Field(None, description="metric summary over frames (rig eval)")

    def record(self, trigger_index: int) -> FrameRecord:
        return self.frames[str(trigger_index)]


def software_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for dist in ("rigcap", "open3d", "numpy", "opencv-contrib-python-headless", "trimesh", "ray"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out


def now() -> datetime:
    return datetime.now(UTC)


def write_job_manifest(out: Path, manifest: JobManifest) -> None:
    manifest.updated = now()
    data = json.dumps(manifest.model_dump(mode="json"), indent=2).encode() + b"\n"
    atomic_write_bytes(out / MANIFEST_NAME, data)


def read_job_manifest(out: Path) -> JobManifest:
    path = Path(out) / MANIFEST_NAME
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise JobError(f"{path} not found: is {out} a job folder (made by 'rig reconstruct')?") from e
    except (OSError, ValueError) as e:
        raise JobError(
            f"{path} is not readable JSON ({e}): delete the job folder and run the job again"
        ) from e
    if isinstance(raw, dict) and int(raw.get("format_version", 0)) > JOB_FORMAT_VERSION:
        raise JobError(f"{path} was written by a newer rigcap: upgrade rigcap to read it")
    try:
        return JobManifest.model_validate(raw)
    except ValidationError as e:
        raise JobError(f"{path} is not a job manifest: {e}") from e


class JobOwner(_Frozen):
    """The run holding a job folder, as written into ``<out>/.job.lock`` once it has the lock."""

    pid: int = Field(description="process id of the run")
    host: str = Field(description="host the run is on")
    since: datetime = Field(description="when it took the folder (UTC)")
    command: list[str] = Field(description="its command line (sys.argv)")

    def describe(self) -> str:
        cmd = shlex.join([Path(self.command[0]).name, *self.command[1:]]) if self.command else "?"
        return f"pid {self.pid} on host {self.host} since {self.since:%Y-%m-%d %H:%M:%S} UTC ({cmd})"


@contextmanager
def hold_job_folder(out: Path) -> Iterator[JobOwner]:
    """Holds the job folder ``out`` for this run: an exclusive ``flock`` on ``<out>/.job.lock``, which says who
    holds it. Raises JobFolderInUse, naming the holder, when another run (another process, or another call in
    this one) has it. The kernel releases the lock when the process dies, even by SIGKILL, so a killed run
    leaves nothing stale. The lock file is never deleted or replaced: the lock lives on its inode, and a new
    file would let a second run lock that while the first still holds the old one."""
    path = out / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by worker processes
    except OSError as e:
        raise JobError(f"cannot open {path} ({e}): the job folder must be writable by this user") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            owner = _read_owner(fd)
            who = f"by {owner.describe()}" if owner else f"by another run (not yet named in {path})"
            raise JobFolderInUse(
                f"job folder {out} is in use {who}: wait for it or stop it; a killed run releases the folder "
                "by itself",
                folder=out,
                pid=owner.pid if owner else None,
                host=owner.host if owner else None,
            ) from e
        except OSError as e:
            raise JobError(
                f"cannot lock {path} ({e}): put the job folder on a file system with locks (local, NFSv4)"
            ) from e
        owner = JobOwner(pid=os.getpid(), host=socket.gethostname(), since=now(), command=list(sys.argv))
        os.ftruncate(fd, 0)
        os.pwrite(fd, owner.model_dump_json().encode() + b"\n", 0)
        try:
            yield owner
        finally:
            os.ftruncate(fd, 0)  # free: nobody to name
    finally:
        os.close(fd)  # releases the lock


def _read_owner(fd: int, tries: int = 20) -> JobOwner | None:
    """Who holds the lock; None if it is still unwritten (the moment after the holder took the lock)."""
    for _ in range(tries):
        try:
            return JobOwner.model_validate_json(os.pread(fd, 1 << 16, 0))
        except ValidationError:
            time.sleep(0.05)
    return None


def parse_frames(frames: str | None, available: list[int]) -> list[int]:
    """Trigger indices selected by ``frames`` ('A:B', 'A:', ':B', 'N' or None) among ``available``."""
    if frames is None or frames.strip() in ("", ":"):
        return list(available)
    text = frames.strip()
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            lo = int(a) if a.strip() else None
            hi = int(b) if b.strip() else None
        else:
            lo = int(text)
            hi = lo + 1
    except ValueError as e:
        raise JobError(f"frame range {frames!r} is not 'A:B', 'A:', ':B' or 'N' (trigger indices)") from e
    if lo is not None and hi is not None and hi <= lo:
        raise JobError(f"frame range {frames!r} is empty: B must be greater than A in 'A:B'")
    chosen = [i for i in available if (lo is None or i >= lo) and (hi is None or i < hi)]
    if not chosen:
        span = f"{available[0]}..{available[-1]}" if available else "none"
        raise JobError(f"frame range {frames!r} selects no trigger index of the take (it has {span})")
    return chosen
