#!/usr/bin/env python
"""Turn a replay folder (NAME-color.png + NAME-depth.png, as ``maqp run --source replay:DIR`` reads it) into a ROS 2
bag with the topics of the RealSense ROS driver (``/camera/color/image_raw`` rgb8, ``/camera/aligned_depth_to_color/
image_raw`` 16UC1 in mm, their ``camera_info``), e.g. to try ``maqp run --source rosbag:...`` without a robot.

    python scripts/replay_to_rosbag.py ../shared/data/realsense/sugar runs/sugar_bag              # MCAP storage
    python scripts/replay_to_rosbag.py ../shared/data/realsense/sugar runs/sugar_db3 --storage sqlite3 --fps 30

Stamps: ``--start`` (Unix seconds) + i / ``--fps``. Intrinsics: the folder's (``intrinsics.json``, else the D435
defaults, as the replay source decides); ``--no-camera-info`` leaves the camera-info topics out.
"""

from __future__ import annotations

import argparse
import warnings

from maqp.safety.sources import create_source
from maqp.safety.sources.rosbag import write_rgbd_bag


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", help="replay folder")
    ap.add_argument("out", help="the ROS 2 bag folder to create (must not exist)")
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    ap.add_argument("--fps", type=float, default=6.0, help="frame rate of the stamps (default 6, the replay's)")
    ap.add_argument("--start", type=float, default=1_700_000_000.0, help="first stamp, Unix seconds")
    ap.add_argument("--depth-encoding", default="16UC1", choices=("16UC1", "32FC1"))
    ap.add_argument("--no-camera-info", action="store_true")
    args = ap.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the D435-defaults warning of folders without intrinsics.json
        src = create_source(f"replay:{args.folder}")
    frames, bad = [], []
    for i, f in enumerate(src):
        if not f.ok:
            bad.append(f"{f.name}: {f.error}")
            continue
        frames.append((f.rgb, f.depth, int(round(args.start * 1e9)) + int(round(i * 1e9 / args.fps))))
    counts = write_rgbd_bag(args.out, frames, None if args.no_camera_info else src.intrinsics, storage=args.storage,
                            depth_encoding=args.depth_encoding)
    print(f"{args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    for b in bad:
        print(f"skipped {b}")


if __name__ == "__main__":
    main()
