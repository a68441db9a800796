"""Throughput of the scene renderer, writers included.

``python -m epidiff.bench.render_bench --frames 100 --height 480 --width 640 --out DIR``
renders ``--frames`` stereo frames per layout (KITTI: grey left + right PNG + left depth
``.npy``; TartanAir: RGB left + right PNG + left depth ``.npy``) into a scratch folder under
``DIR``, writes ``DIR/render_bench.json`` and prints it. Frames/s counts stereo frames
(two rendered views and one depth map each), setup (scene, textures) included.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

from epidiff.cli import ArgumentParser, reports_errors
from epidiff.config import from_dict
from epidiff.data.render import RenderConfig, render_kitti_layout, render_tartanair_layout
from epidiff.io.atomic_files import atomic_save_json

LAYOUTS = ("kitti", "tartanair")


def run_bench(out: Path, frames: int, height: int, width: int, layouts: tuple[str, ...], keep: bool = False) -> dict:
    """Render each layout once into ``out/_render_bench_data`` and time it.

    Returns:
        ``{"frames", "height", "width", "cpu_count", "platform", "layouts": {name:
        {"seconds", "frames_per_s"}}, "frames_per_s"}`` (the last: all layouts together).
    """
    out.mkdir(parents=True, exist_ok=True)
    scratch = out / "_render_bench_data"
    shutil.rmtree(scratch, ignore_errors=True)
    cfg = from_dict(RenderConfig, {"n_frames": frames, "height": height, "width": width, "write_depth": True})
    results = {}
    try:
        for layout in layouts:
            t0 = time.perf_counter()
            if layout == "kitti":
                render_kitti_layout(scratch / "kitti", ["00"], cfg, progress=True)
            else:
                render_tartanair_layout(scratch / "tartanair", cfg, progress=True)
            dt = time.perf_counter() - t0
            results[layout] = {"seconds": round(dt, 3), "frames_per_s": round(frames / dt, 3)}
    finally:
        if not keep:
            shutil.rmtree(scratch, ignore_errors=True)
    total = sum(r["seconds"] for r in results.values())
    report = {
        "frames": frames,
        "height": height,
        "width": width,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "layouts": results,
        "frames_per_s": round(frames * len(results) / total, 3) if total > 0 else None,
    }
    atomic_save_json(out / "render_bench.json", report)
    return report


@reports_errors("python -m epidiff.bench.render_bench")
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="python -m epidiff.bench.render_bench", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100, help="stereo frames per layout")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--out", type=Path, required=True, help="folder for render_bench.json")
    p.add_argument("--layouts", default=",".join(LAYOUTS), help="comma-separated subset of kitti,tartanair")
    p.add_argument("--keep", action="store_true", help="keep the rendered data under OUT/_render_bench_data")
    a = p.parse_args(argv)
    layouts = tuple(x.strip() for x in a.layouts.split(",") if x.strip())
    bad = [x for x in layouts if x not in LAYOUTS]
    if bad or not layouts:
        p.error(f"--layouts: expected a subset of {','.join(LAYOUTS)}, got {a.layouts!r}")
    if a.frames < 1:
        p.error(f"--frames: expected >= 1, got {a.frames}")
    report = run_bench(a.out, a.frames, a.height, a.width, layouts, a.keep)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
