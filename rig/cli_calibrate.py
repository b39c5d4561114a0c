"""`rig calibrate`: printable targets, solves from takes or any cameras' videos/images, reports, exports.

``calibration/`` never reads takes (it does not import ``capture``); the take -> observations conversion lives
here: sync sets are decoded through ``capture.reader.Take`` and handed to ``calibration.observations``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

log = logging.getLogger(__name__)
console = Console()

JsonOpt = Annotated[bool, typer.Option("--json", help="print machine-readable JSON")]
TargetOpt = Annotated[
    Path, typer.Option("--target", "-t", help="target YAML (configs/targets/*.yaml or Kalibr's)")
]


def _load_target(path: Path) -> Any:
    from calibration.target_io import load_target

    if not path.exists():
        repo = Path(__file__).resolve().parents[1] / "configs" / "targets" / f"{path}.yaml"
        if repo.exists():
            path = repo
    return load_target(path)


class TakeInput:
    """A take opened for calibration: observations, depth maps of detected views, ground truth."""

    def __init__(self, take_dir: Path, target: Any, *, every: int, depth_views: int) -> None:
        from calibration.observations import detect_views
        from capture.reader import Take

        self.take = Take.open(take_dir)
        self.depth: dict[tuple[str, int], np.ndarray] = {}  # depth maps of views where the board was found
        self._last_depth: np.ndarray | None = None
        self._depth_views = depth_views
        self._kept: dict[str, int] = {}
        self._times: dict[tuple[str, int], float] = {}  # each frame's rig time (s): --time-offsets
        self.obs = detect_views(
            target, self._frames(every), camera_ids=self.take.camera_ids, on_detection=self._keep_depth
        ).with_times(self._times)

    def _keep_depth(self, view: int, camera_id: str, n_corners: int) -> None:
        depth, self._last_depth = self._last_depth, None
        if depth is None or n_corners < 6 or self._kept.get(camera_id, 0) >= self._depth_views:
            return
        self.depth[(camera_id, view)] = depth
        self._kept[camera_id] = self._kept.get(camera_id, 0) + 1

    def _frames(self, every: int) -> Iterator[tuple[int, str, np.ndarray]]:
        for sync in self.take.sync_sets():
            for cid, frame in sync.items():
                ti = frame.trigger_index
                if ti is None or ti % every or frame.colour_bgr is None:
                    continue
                self._last_depth = frame.depth_mm if self._depth_views > 0 else None
                self._times[(cid, ti)] = float(frame.rig_ts_s)
                yield ti, cid, frame.colour_bgr

    def factory(self) -> dict[str, Any]:
        """The intrinsics the devices reported (the take manifest's colour streams)."""
        from calibration.models import Intrinsics

        out = {}
        for cam in self.take.cameras:
            c = cam.colour
            out[cam.camera_id] = Intrinsics.from_K("pinhole-radtan", c.width, c.height, c.K, c.dist)
        return out

    def depth_sizes(self) -> dict[str, tuple[int, int]]:
        return {cam.camera_id: (cam.depth.width, cam.depth.height) for cam in self.take.cameras if cam.depth}

    def ground_truth(self) -> dict[str, Any] | None:
        gt = self.take.gt_path
        if gt is None or not (gt / "cameras.json").exists():
            return None
        from calibration.models import Intrinsics

        data = json.loads((gt / "cameras.json").read_text())
        out: dict[str, Any] = {"T_world_cam": {}, "intrinsics": {}}
        for c in data["cameras"]:
            out["T_world_cam"][c["id"]] = np.asarray(c["T_world_cam"], dtype=np.float64)
            col = c["colour"]
            out["intrinsics"][c["id"]] = Intrinsics.from_K(
                "pinhole-radtan", col["width"], col["height"], col["K"], col["dist_k1_k2_p1_p2_k3"]
            )
        return out


def _depth_checks(result: Any, inp: TakeInput) -> dict[str, dict[str, Any]]:
    from calibration.depthcheck import DepthView, depth_check
    from calibration.errors import CalibrationError
    from calibration.transforms import invert_T

    sizes = inp.depth_sizes()
    out: dict[str, dict[str, Any]] = {}
    for cid in result.camera_ids:
        views = [
            DepthView(d, invert_T(result.T_world_cam[cid]) @ result.T_world_board[v])
            for (c, v), d in inp.depth.items()
            if c == cid and v in result.T_world_board
        ]
        if not views or cid not in sizes:
            continue
        intr = result.intrinsics[cid].scaled(*sizes[cid])
        try:
            out[cid] = depth_check(result.target, intr, views).to_dict()
        except CalibrationError as e:
            out[cid] = {"error": str(e)}
    return out


def _print_summary(summary: dict[str, Any], title: str) -> None:
    table = Table(title=title)
    cols = ["camera", "model", "views", "RMS px", "median px", "p95 px", "rejected", "board dist RMSE mm"]
    gt = summary.get("ground_truth")
    if gt:
        cols += ["rot err deg", "trans err mm"]
    timed = any("clock_offset_ms" in c["quality"] for c in summary["cameras"].values())
    if timed:
        cols += ["clock offset ms", "frame jitter ms"]
    for c in cols:
        table.add_column(c)
    for cid, cam in summary["cameras"].items():
        q = cam["quality"]
        row = [cid, cam["model"], str(q.get("n_views", "")), f"{q.get('rms_px', float('nan')):.3f}",
               f"{q.get('median_px', float('nan')):.3f}", f"{q.get('p95_px', float('nan')):.3f}",
               str(q.get("n_rejected", "")), f"{q.get('board_distance_rmse_mm') or float('nan'):.2f}"]  # fmt: skip
        if gt:
            g = gt["cameras"].get(cid, {})
            row += [
                f"{g.get('rotation_error_deg', float('nan')):.4f}",
                f"{g.get('translation_error_mm', float('nan')):.2f}",
            ]
        if timed:
            row += [
                f"{q.get('clock_offset_ms', float('nan')):+.1f}",
                f"{q.get('frame_jitter_ms_rms', float('nan')):.1f}",
            ]
        table.add_row(*(escape(r) for r in row))
    console.print(table)
    for w in summary.get("warnings", []):
        console.print(f"[yellow]warning:[/] {escape(w)}")


def _summary(cal: Any) -> dict[str, Any]:
    data: dict[str, Any] = cal.model_dump(mode="json")
    return {
        "cameras": {
            cid: {
                "model": c["model"],
                "quality": c["quality"],
                "depth_check": c["depth_check"],
                "T_world_cam": c["T_world_cam"],
            }
            for cid, c in data["cameras"].items()
        },
        "overall": data["quality"].get("overall"),
        "board_distance_mm": data["quality"].get("board_distance_mm"),
        "warnings": data["quality"].get("warnings", []),
        "world_frame": data["world_frame"],
        "ground_truth": data["ground_truth"],
        "timings_s": data["provenance"].get("timings_s"),
    }


def register(app: typer.Typer) -> None:
    """Adds ``rig calibrate target|solve|report|export``."""
    cal_app = typer.Typer(
        no_args_is_help=True, help="Calibrate the rig: print targets, solve, report, export."
    )
    app.add_typer(cal_app, name="calibrate")
    from rig import cli_wizard

    cli_wizard.register(cal_app)

    @cal_app.command("target")
    def target_cmd(
        target: TargetOpt,
        out: Annotated[Path, typer.Option("--out", "-o", help="board.pdf, board.svg or board.png")],
        dpi: Annotated[float, typer.Option(help="raster resolution of the pattern")] = 300.0,
        check: Annotated[
            bool, typer.Option(help="render -> detect self-test of the target definition")
        ] = True,
        as_json: JsonOpt = False,
    ) -> None:
        """Write a printable board at exact physical size, with a ruler to check the printer's scale."""
        from calibration.errors import CalibrationError
        from calibration.printing import describe, self_test, write_printable

        tgt = _load_target(target)
        result: dict[str, Any] = {
            "target": describe(tgt),
            "size_mm": [round(s * 1000, 2) for s in tgt.size_m],
        }
        if check:
            st = self_test(tgt)
            result["self_test"] = {"ok": st.ok, "expected": st.expected, "found": st.found,
                                   "missing_ids": st.missing_ids[:20], "median_error_px": st.median_error_px,
                                   "max_error_px": st.max_error_px}  # fmt: skip
            if not st.ok:
                raise CalibrationError(
                    f"self-test failed for {target}: detected {st.found}/{st.expected} corners, max error "
                    f"{st.max_error_px:.2f} px: the target definition does not match its own pattern (check rows/"
                    "columns, legacy_pattern, dictionary)"
                )
        write_printable(tgt, out, dpi=dpi)
        result["out"] = str(out)
        if as_json:
            print(json.dumps(result, indent=2))
        else:
            console.print(f"wrote {escape(str(out))}: {escape(result['target'])}, "
                          f"{result['size_mm'][0]} x {result['size_mm'][1]} mm + ruler strip; print at 100 %")  # fmt: skip

    @cal_app.command("solve")
    def solve_cmd(
        input_path: Annotated[
            Path, typer.Argument(metavar="INPUT", help="a take, or a folder of videos / camera image folders")
        ],
        target: TargetOpt,
        out: Annotated[Path, typer.Option("--out", "-o", help="calibration YAML to write")] = Path(
            "calib.yaml"
        ),
        report: Annotated[Path | None, typer.Option(help="folder for report.md and its figures")] = None,
        model: Annotated[
            str, typer.Option(help="pinhole-radtan, pinhole-radtan8 or fisheye")
        ] = "pinhole-radtan",
        fix_k3: Annotated[bool, typer.Option("--fix-k3", help="hold k3 = 0 (Kalibr's radtan)")] = False,
        intrinsics: Annotated[bool, typer.Option(help="refine intrinsics in the bundle adjustment")] = True,
        factory: Annotated[bool, typer.Option(help="start from the take's device intrinsics")] = False,
        sync_table: Annotated[
            Path | None, typer.Option(help="sync table CSV (sync_index,cam_id,frame_index)")
        ] = None,
        every: Annotated[int, typer.Option(min=1, help="use every n-th sync set")] = 1,
        floor_view: Annotated[
            int | None, typer.Option(help="sync index where the board lies on the floor: world frame")
        ] = None,
        origin: Annotated[
            str, typer.Option(help="world origin on the floor board: board, centre or corner")
        ] = "board",
        origin_corner: Annotated[
            int | None, typer.Option(help="corner id for --origin corner (AprilGrid: tag*4+1)")
        ] = None,
        reference: Annotated[
            str | None, typer.Option(help="camera fixing the gauge (default: the first)")
        ] = None,
        depth_check: Annotated[bool, typer.Option(help="check depth against the board plane (takes)")] = True,
        time_offsets: Annotated[
            bool,
            typer.Option(
                "--time-offsets",
                help="free-running cameras (webcams): estimate each camera's clock offset from the frame times "
                "of the sync table, with the board's motion between views",
            ),
        ] = False,
        frame_jitter_ms: Annotated[
            float | None,
            typer.Option(
                min=0.1,
                help="with --time-offsets: also a time correction per frame, a Gaussian prior of this sigma "
                "(frames stamped on arrival: 5 ms for USB webcams)",
            ),
        ] = None,
        fix_frame_shifts: Annotated[
            bool,
            typer.Option(
                "--fix-frame-shifts",
                help="move a camera whose frames sit whole sync sets off in the sync table (says so)",
            ),
        ] = False,
        as_json: JsonOpt = False,
    ) -> None:
        """Calibrate every camera (intrinsics and poses) from views of a target."""
        from calibration.calibfile import from_result, save_calibration
        from calibration.errors import CalibrationError
        from calibration.models import check_model
        from calibration.observations import from_folder
        from calibration.quality import ground_truth_errors
        from calibration.solve import SolveOptions, solve
        from calibration.worldframe import WorldFrameSpec

        tgt = _load_target(target)
        cam_model = check_model(model)
        if origin not in ("board", "centre", "corner"):
            raise CalibrationError(f"--origin must be board, centre or corner, got {origin!r}")
        if not input_path.exists():
            raise CalibrationError(
                f"{input_path} does not exist: pass a take folder or a folder of videos/images"
            )
        inp: TakeInput | None = None
        if (input_path / "take.json").exists():
            inp = TakeInput(input_path, tgt, every=every, depth_views=40 if depth_check else 0)
            obs = inp.obs
        else:
            obs = from_folder(input_path, tgt, sync_table=sync_table, every=every)
        opts = SolveOptions(
            model=cam_model, optimise_intrinsics=intrinsics, fix_k3=fix_k3,
            factory=inp.factory() if (inp is not None and factory) else {}, reference=reference,
            world=None if floor_view is None else WorldFrameSpec(floor_view, origin, origin_corner),  # type: ignore[arg-type]
            time_offsets=time_offsets, frame_jitter_ms=frame_jitter_ms, fix_frame_shifts=fix_frame_shifts,
        )  # fmt: skip
        result = solve(obs, tgt, opts)
        gt = inp.ground_truth() if inp is not None else None
        gt_errors = ground_truth_errors(result, gt) if gt else None
        depth = _depth_checks(result, inp) if (inp is not None and depth_check) else {}
        cal = from_result(
            result,
            provenance={"input": str(input_path), "target_file": str(target), "options": {
                "model": cam_model, "fix_k3": fix_k3, "optimise_intrinsics": intrinsics, "factory_start": factory,
                "every": every, "floor_view": floor_view, "origin": origin, "time_offsets": time_offsets,
                "frame_jitter_ms": frame_jitter_ms, "fix_frame_shifts": fix_frame_shifts}},
            ground_truth=gt_errors,
            depth_checks=depth,
            # a take's depth is aligned to its colour on the device (docs/take-format.md)
            T_colour_depth={c: np.eye(4) for c in inp.depth_sizes()} if inp is not None else None,
        )  # fmt: skip
        save_calibration(cal, out)
        summary = _summary(cal)
        summary["calibration"] = str(out)
        if report is not None:
            from calibration.report import write_report

            summary["report"] = str(write_report(result, report, ground_truth=gt_errors, depth_checks=depth))
        if as_json:
            print(json.dumps(summary, indent=2, default=str))
        else:
            _print_summary(summary, f"calibration of {len(result.camera_ids)} cameras: {out}")
            if report is not None:
                console.print(f"report: {escape(summary['report'])}")

    @cal_app.command("report")
    def report_cmd(
        calibration: Annotated[Path, typer.Argument(help="calibration YAML")], as_json: JsonOpt = False
    ) -> None:
        """A calibration file's cameras and quality figures."""
        from calibration.calibfile import load_calibration

        cal = load_calibration(calibration)
        summary = _summary(cal)
        if as_json:
            print(json.dumps(summary, indent=2, default=str))
        else:
            _print_summary(summary, f"{calibration} ({cal.created}, world: {cal.world_frame})")

    @cal_app.command("export")
    def export_cmd(
        calibration: Annotated[Path, typer.Argument(help="calibration YAML")],
        fmt: Annotated[str, typer.Option("--format", "-f", help="kalibr, opencv, colmap or nerfstudio")],
        out: Annotated[
            Path | None, typer.Option("--out", "-o", help="output file (folder for colmap)")
        ] = None,
        as_json: JsonOpt = False,
    ) -> None:
        """Export a calibration to another tool's format."""
        from calibration.calibfile import load_calibration
        from calibration.exports import default_name, export

        cal = load_calibration(calibration)
        from calibration.exports import FORMATS

        if fmt not in FORMATS:
            from calibration.errors import CalibrationError

            raise CalibrationError(f"unknown export format {fmt!r}: use one of {', '.join(FORMATS)}")
        target = out or calibration.parent / default_name(fmt)
        written = export(cal, fmt, target)
        if as_json:
            print(json.dumps({"format": fmt, "out": str(written)}))
        else:
            console.print(f"wrote {escape(str(written))} ({fmt})")
