"""`reach-stack bench rig`: how much of a rig's tool marker, target ball and stand the camera sees near the target.

For `--poses` arm poses (the policy joints offset from home uniformly over the target region's span, the
policy's workspace) and each distance in `--distances-cm`, the target ball is placed that far from the tool
point in a random direction and the scene is rendered at the policy's 84x84 and at 640x480 (the camera target's
localisation size), once as drawn and once with the body made invisible: the pixels that differ are the ones it
shows. Reported per distance, for the marker and for the target ball: the share of cases in which it shows (at
least one pixel) and its median pixel count at each size; for the stand, its pixels at 84x84 and the share of
the image rows from its top to its foot that show it (a post thinner than a pixel breaks up into dots). Cases
with the target outside the image are skipped. Poses and directions come from the benchmark's own seed
(default 1900).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from tqdm import tqdm

from hal.sim.scene import RGBA, SimScene, camera_matrices, camera_view_problem, project_point
from reach_stack.camera_target import LOCALISATION_SIZE_PX
from reach_stack.scene_objects import DEFAULT_RIG, RIGS, TargetBodies, TargetLooks, rig_looks
from reach_stack.targets import TargetConfig
from robots.catalogue import list_robots
from robots.description import RobotDescription
from robots.user_robot import resolve_robot

DISTANCES_CM = (10.0, 5.0, 3.0, 2.0, 1.0)
POLICY_SIZE_PX = (84, 84)
# a pixel that changes by more than this many levels (of 255) in a channel shows the body; TinyRenderer
# flickers a few pixels of a 640x480 frame by a level or two from one render to the next
CHANGED_LEVELS = 8


@dataclass(frozen=True)
class Shown:
    """Pixels a body shows in one frame at each size: policy (84x84) and localisation (640x480)."""

    policy_px: int
    large_px: int


def _invisible(rgba: RGBA) -> RGBA:
    return rgba[0], rgba[1], rgba[2], 0.0  # TinyRenderer skips alpha-0 shapes


def shown_pixels(scene: SimScene, body: int, rgba: RGBA, size_px: tuple[int, int]) -> np.ndarray:
    """Mask (H x W bool) of the pixels that change by more than CHANGED_LEVELS when `body` (drawn in `rgba`) is
    made invisible."""
    drawn = scene.render(*size_px)
    scene.set_body_color(body, _invisible(rgba))
    try:
        hidden = scene.render(*size_px)
    finally:
        scene.set_body_color(body, rgba)
    return np.any(np.abs(drawn.astype(np.int16) - hidden) > CHANGED_LEVELS, axis=2)


def body_shown(scene: SimScene, body: int, rgba: RGBA) -> Shown:
    """The pixels `body` (drawn in `rgba`) shows at 84x84 and at 640x480."""
    return Shown(int(shown_pixels(scene, body, rgba, POLICY_SIZE_PX).sum()),
                 int(shown_pixels(scene, body, rgba, LOCALISATION_SIZE_PX).sum()))


def stand_row_cover(scene: SimScene, bodies: TargetBodies) -> tuple[int, float]:
    """(pixels the first stand shows at 84x84, share of the image rows from its top to its foot that show it)."""
    stand, rgba = bodies.stands[0], bodies.looks.stand_rgba
    assert rgba is not None
    mask = shown_pixels(scene, stand, rgba, POLICY_SIZE_PX)
    target = bodies.positions_m[0]
    top, foot = target - [0.0, 0.0, bodies.looks.radius_m], np.array([target[0], target[1], 0.0])
    view, projection = camera_matrices(replace(scene.camera, width_px=84, height_px=84), scene.camera.eye_m,
                                       scene.camera.look_at_m)
    rows = [(1.0 - ndc[1]) / 2.0 * POLICY_SIZE_PX[1] for ndc in (project_point(view, projection, top),
                                                               project_point(view, projection, foot))]
    first, last = int(np.ceil(min(rows))), int(np.floor(max(rows)))
    first, last = max(first, 0), min(last, POLICY_SIZE_PX[1] - 1)
    if last < first:
        return int(mask.sum()), 0.0
    return int(mask.sum()), float(np.mean(mask[first:last + 1].any(axis=1)))


def bench_rig(desc: RobotDescription, rig: str, n_poses: int, distances_cm: tuple[float, ...], seed: int,
              progress: bool = True) -> dict[str, Any]:
    """The marker's and the stand's visibility over `n_poses` poses and `distances_cm` (module docstring)."""
    looks: TargetLooks = rig_looks(rig)
    scene = SimScene(desc)
    rng = np.random.default_rng(seed)
    span = np.asarray(TargetConfig().span_deg)
    marker: dict[float, list[Shown]] = {d: [] for d in distances_cm}
    target: dict[float, list[Shown]] = {d: [] for d in distances_cm}
    stand: list[tuple[int, float]] = []
    try:
        bodies = TargetBodies(scene, looks)
        for _ in tqdm(range(n_poses), disable=None if progress else True, unit="pose"):
            q = desc.home.copy()
            q[list(desc.policy_joints)] += np.radians(rng.uniform(-span, span))
            scene.set_joint_positions(q)
            tool = scene.ee_position()
            for d in distances_cm:
                direction = rng.normal(size=3)
                target_m = tool + d / 100.0 * direction / np.linalg.norm(direction)
                if camera_view_problem(scene.camera, scene.camera.eye_m, scene.camera.look_at_m, target_m):
                    continue
                bodies.place(target_m[None])
                target[d].append(body_shown(scene, bodies.targets[0], looks.rgba))
                if bodies.marker is not None and looks.marker_rgba is not None:
                    marker[d].append(body_shown(scene, bodies.marker, looks.marker_rgba))
                if bodies.stands and d == distances_cm[0]:
                    stand.append(stand_row_cover(scene, bodies))
    finally:
        scene.close()
    stand_stats = ({"cases": len(stand), "median_px_84": float(np.median([s[0] for s in stand])),
                    "row_cover_84_median": float(np.median([s[1] for s in stand])),
                    "row_cover_84_min": float(np.min([s[1] for s in stand]))} if stand else None)
    return {"robot": desc.name, "rig": rig, "poses": n_poses, "seed": seed,
            "marker": _rows(marker) if looks.marker_rgba is not None else None, "target": _rows(target),
            "stand": stand_stats}


def _rows(shown_by_distance: dict[float, list[Shown]]) -> list[dict[str, Any]]:
    rows = []
    for d, shown in shown_by_distance.items():
        policy = np.array([s.policy_px for s in shown])
        large = np.array([s.large_px for s in shown])
        rows.append({"distance_cm": d, "cases": len(shown),
                     "visible_84": float(np.mean(policy > 0)) if len(shown) else None,
                     "median_px_84": float(np.median(policy)) if len(shown) else None,
                     "visible_640x480": float(np.mean(large > 0)) if len(shown) else None,
                     "median_px_640x480": float(np.median(large)) if len(shown) else None})
    return rows


def _text(r: dict[str, Any]) -> str:
    lines = [f"{r['robot']} ({r['rig']}, {r['poses']} poses, seed {r['seed']})"]
    for body in ("marker", "target"):
        for row in r[body] or []:
            if row["cases"]:
                lines.append(f"  {body} at {row['distance_cm']:g} cm: visible in {100 * row['visible_84']:.0f} % at "
                             f"84x84 (median {row['median_px_84']:g} px), {100 * row['visible_640x480']:.0f} % at "
                             f"640x480 (median {row['median_px_640x480']:g} px) of {row['cases']}")
    if r["marker"] is None:
        lines.append("  no tool marker")
    if r["stand"] is not None:
        s = r["stand"]
        lines.append(f"  stand at 84x84: median {s['median_px_84']:g} px, rows shown median "
                     f"{100 * s['row_cover_84_median']:.0f} % (min {100 * s['row_cover_84_min']:.0f} %) "
                     f"of {s['cases']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark for each robot and print the figures."""
    results = [bench_rig(resolve_robot(name), args.rig, args.poses, tuple(args.distances_cm), args.seed,
                         progress=not args.json) for name in args.robots]
    print(json.dumps(results) if args.json else "\n".join(_text(r) for r in results))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench rig`."""
    from reach_stack.cli_args import positive_float, positive_int

    p = subparsers.add_parser("rig", help="how much of a rig's tool marker, target and stand the camera shows near "
                                          "the target", description=__doc__.splitlines()[0])
    p.add_argument("--rig", default=DEFAULT_RIG, choices=sorted(RIGS),
                   help=f"the rig to measure (default {DEFAULT_RIG})")
    p.add_argument("--robots", nargs="+", default=list_robots(), metavar="ROBOT",
                   help="catalogue robot names or user robot configs .toml/.json "
                        f"(default: all of {', '.join(list_robots())})")
    p.add_argument("--poses", type=positive_int, default=24, help="arm poses per robot (default 24)")
    p.add_argument("--distances-cm", nargs="+", type=positive_float, default=list(DISTANCES_CM), metavar="CM",
                   help="tool-to-target distances [cm] (default 10 5 3 2 1)")
    p.add_argument("--seed", type=int, default=1900, help="seed of poses and directions (default 1900)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)
