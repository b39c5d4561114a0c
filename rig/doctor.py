"""``rig doctor``: is this machine ready to capture? Each check says ok / warn / fail / skip and what to do."""

from __future__ import annotations

import ctypes.util
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from rig.config import OakCameraConfig, RigConfig

Check = dict[str, str]


def _check(name: str, status: str, detail: str) -> Check:
    return {"name": name, "status": status, "detail": detail}


def check_depthai() -> Check:
    # depthai's logger writes start-up warnings to file descriptor 1: send them to stderr, so `--json` stays JSON
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        import depthai

        return _check("depthai", "ok", f"depthai {depthai.__version__}")
    except ImportError:
        return _check("depthai", "fail", "depthai is not installed: pip install depthai")
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def check_libusb() -> Check:
    lib = ctypes.util.find_library("usb-1.0")
    if lib:
        return _check("libusb", "ok", lib)
    return _check("libusb", "fail", "libusb-1.0 not found: sudo apt-get install libusb-1.0-0")


def check_udev(rules_dir: Path = Path("/etc/udev/rules.d")) -> Check:
    rules = []
    if rules_dir.is_dir():
        for f in rules_dir.glob("*.rules"):
            try:
                if "03e7" in f.read_text(errors="replace"):
                    rules.append(f.name)
            except OSError:
                continue
    if rules:
        return _check("udev rules for OAK (vendor 03e7)", "ok", ", ".join(sorted(rules)))
    return _check(
        "udev rules for OAK (vendor 03e7)",
        "warn",
        'none: echo \'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666"\' | sudo tee '
        "/etc/udev/rules.d/80-movidius.rules && sudo udevadm control --reload-rules && sudo udevadm trigger",
    )


def check_usb_permissions(bus: Path = Path("/dev/bus/usb")) -> Check:
    """Movidius/OAK devices (vendor 03e7) attached and whether this user can open them."""
    found, denied = [], []
    sysfs = Path("/sys/bus/usb/devices")
    for dev in sysfs.glob("*") if sysfs.is_dir() else []:
        try:
            if (dev / "idVendor").read_text().strip() != "03e7":
                continue
            busnum = int((dev / "busnum").read_text())
            devnum = int((dev / "devnum").read_text())
        except (OSError, ValueError):
            continue
        node = bus / f"{busnum:03d}" / f"{devnum:03d}"
        found.append(str(node))
        if not os.access(node, os.R_OK | os.W_OK):
            denied.append(str(node))
    if not found:
        return _check("OAK USB access", "skip", "no OAK attached over USB")
    if denied:
        return _check(
            "OAK USB access", "fail", f"no read/write access to {', '.join(denied)}: install the udev rule"
        )
    return _check("OAK USB access", "ok", f"{len(found)} OAK device(s): {', '.join(found)}")


def check_disk(takes_dir: Path, min_free_gb: float) -> list[Check]:
    target = (
        takes_dir if takes_dir.exists() else next((p for p in takes_dir.parents if p.exists()), Path("."))
    )
    usage = shutil.disk_usage(target)
    free_gb = usage.free / 1e9
    status = "ok" if free_gb >= 2 * min_free_gb else "warn" if free_gb >= min_free_gb else "fail"
    out = [
        _check("free disk", status, f"{free_gb:.1f} GB free at {target} (takes stop at {min_free_gb:g} GB)")
    ]
    out.append(check_write_speed(target))
    return out


def check_write_speed(folder: Path, size_mb: int = 64, need_mb_s: float = 100.0) -> Check:
    """Writes ``size_mb`` with fsync and times it (4 cameras of MJPEG + raw depth need ~80 MB/s)."""
    block = os.urandom(1 << 20)
    try:
        fd, path = tempfile.mkstemp(dir=folder, prefix=".rig-doctor-")
    except OSError as e:
        return _check("disk write speed", "fail", f"cannot write in {folder}: {e.strerror}")
    try:
        t0 = time.perf_counter()
        with os.fdopen(fd, "wb") as fh:
            for _ in range(size_mb):
                fh.write(block)
            fh.flush()
            os.fsync(fh.fileno())
        speed = size_mb / max(time.perf_counter() - t0, 1e-6)
    finally:
        Path(path).unlink(missing_ok=True)
    status = "ok" if speed >= need_mb_s else "warn"
    return _check(
        "disk write speed", status, f"{speed:.0f} MB/s with fsync ({size_mb} MB; want >= {need_mb_s:.0f})"
    )


def check_trigger_box(rig: RigConfig) -> Check:
    box = rig.trigger_box
    if box is None or not box.enabled:
        return _check("trigger box", "skip", "no trigger box configured: cameras will use software sync")
    from rig.sync.triggerbox import probe

    info = probe(box.port, baud=box.baud)
    where = "built-in emulator" if box.port == "sim" else box.port
    if not info.get("reachable"):
        return _check("trigger box", "fail", f"{where}: {info.get('error')}")
    return _check(
        "trigger box",
        "ok",
        f"{where}: {info.get('id')}, protocol {info.get('protocol')}, round trip {info.get('round_trip_ms')} ms, "
        f"clock residual {info.get('clock_residual_us')} us",
    )


def check_clock_sync(rig: RigConfig) -> Check:
    oaks = [c for c in rig.cameras if isinstance(c, OakCameraConfig)]
    if not oaks:
        return _check("device clock sync", "skip", "simulated cameras only (their clocks are modelled)")
    return _check(
        "device clock sync",
        "skip",
        "measured while streaming: `rig status` shows each camera's clock-fit error once the rig streams",
    )


def run_checks(rig: RigConfig, takes_dir: Path | None = None) -> list[Check]:
    checks = [check_depthai(), check_libusb(), check_udev(), check_usb_permissions()]
    checks += check_disk(takes_dir or rig.storage.takes_dir, rig.storage.min_free_gb)
    checks += [check_trigger_box(rig), check_clock_sync(rig)]
    return checks
