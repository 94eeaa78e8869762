"""Scenes and motions for the benchmarks that the built-in scenes are too short for.

The built-in hallway is 44 m long, a 30 s capture. The cost suite needs 10 min and 1 h of
rolling (about 0.5 and 3 km), so :func:`long_hallway_toml` writes the same corridor (2.2 m wide,
2.7 m high, doors every 6.5 m on alternating sides, a ceiling light every 3 m, radiators) as long
as asked, and :func:`steady_pushes` pushes the wheel every few seconds for the whole capture, as
an operator walking behind it does.
"""

from __future__ import annotations

import math
from pathlib import Path


def long_hallway_toml(path: Path, length_m: float, *, half_width_m: float = 1.1) -> Path:
    """Write a scene TOML: the built-in hallway stretched to ``length_m`` (and widened to
    ``half_width_m`` either side of the path; the built-in's is 1.1 m); returns ``path``."""
    end = math.ceil(length_m + 20.0)
    w = half_width_m
    fx = w + 0.5  # the floor reaches under the walls
    doors_r = ", ".join(
        f"{{ at_m = {4.5 + 13.0 * k:.1f}, width_m = 1.0, depth_m = 0.15 }}"
        for k in range(int((end - 2) // 13))
    )
    doors_l = ", ".join(
        f"{{ at_m = {11.0 + 13.0 * k:.1f}, width_m = 1.0, depth_m = 0.15 }}"
        for k in range(int((end - 9) // 13))
    )
    text = f"""
name = "long-hallway"
description = "the built-in hallway stretched to {end} m"
[start]
xy_m = [0.0, 0.0]
heading_deg = 0.0
[floor]
x_m = [{-fx}, {fx}]
y_m = [-4.6, {end + 0.6}]
cell_m = 0.5
reflectivity = 0.45
texture = 0.08
[ceiling]
z_m = 2.7
cell_m = 2.0
reflectivity = 0.75
texture = 0.05
[[wall]]
from_m = [{w}, -4.5]
to_m = [{w}, {end + 0.5}]
thickness_m = 0.25
reflectivity = 0.7
doors = [{doors_r}]
[[wall]]
from_m = [{-w}, {end + 0.5}]
to_m = [{-w}, -4.5]
thickness_m = 0.25
reflectivity = 0.7
doors = [{doors_l}]
[[wall]]
from_m = [{-fx}, -4.0]
to_m = [{fx}, -4.0]
thickness_m = 0.25
[[wall]]
from_m = [{fx}, {end}]
to_m = [{-fx}, {end}]
thickness_m = 0.25
[[box]]
xy_m = [0.0, -2.0]
size_m = [0.6, 1.2, 0.06]
bottom_z_m = 2.64
reflectivity = 0.95
repeat = {int(end // 3) + 1}
step_m = [0.0, 3.0]
[[box]]
xy_m = [{w - 0.05}, 7.0]
size_m = [0.1, 1.2, 0.6]
above_floor_m = 0.15
reflectivity = 0.8
repeat = {int(end // 8)}
step_m = [0.0, 8.0]
"""
    path.write_text(text, encoding="utf-8")
    return path


def steady_pushes(
    duration_s: float, *, every_s: float = 6.0, impulse_N_s: float = 8.0
) -> list[str]:
    """``--set`` overrides for a push every ``every_s`` (a strong first push from rest)."""
    times = [0.5 + every_s * k for k in range(int((duration_s - 1.0) // every_s) + 1)]
    impulses = [22.0] + [impulse_N_s] * (len(times) - 1)
    return [
        f"simulate.motion.push_times_s=[{', '.join(f'{t:.2f}' for t in times)}]",
        f"simulate.motion.push_impulses_N_s=[{', '.join(f'{j:.1f}' for j in impulses)}]",
        "simulate.motion.heading_drift_m_per_10m=0.0",  # a 3 km corridor is straight
    ]
