#!/usr/bin/env python3
"""Writes the trajectory files of config/paths/ (docs/missions.md): point C's position sampled in
time along a geometric path, at a speed that ramps up from rest and back down to rest
(v(t) = V (1 - cos(pi t / T_ramp)) / 2 at both ends), so every trajectory starts and ends at rest.
Run from this directory: python3 make_paths.py (the figure eight is written by its own formula,
see its header)."""
import math


def polyline(pieces, step=0.001):
    """Dense points of a path made of ('line', length) and ('arc', radius, angle) pieces, from
    (0, 0) heading along +x; positive angles turn left."""
    x, y, heading = 0.0, 0.0, 0.0
    points = [(x, y)]
    for piece in pieces:
        if piece[0] == "line":
            n = max(1, round(piece[1] / step))
            for _ in range(n):
                x += piece[1] / n * math.cos(heading)
                y += piece[1] / n * math.sin(heading)
                points.append((x, y))
        else:
            _, radius, angle = piece
            n = max(1, round(radius * abs(angle) / step))
            for _ in range(n):
                heading_step = angle / n
                # a chord of the arc
                mid = heading + heading_step / 2
                chord = 2 * radius * math.sin(abs(heading_step) / 2)
                x += chord * math.cos(mid)
                y += chord * math.sin(mid)
                heading += heading_step
                points.append((x, y))
    return points


def along(points, s):
    """The point at arc length s of a dense polyline (linear between points)."""
    lengths = along.cache.get(id(points))
    if lengths is None:
        lengths = [0.0]
        for (x0, y0), (x1, y1) in zip(points, points[1:]):
            lengths.append(lengths[-1] + math.hypot(x1 - x0, y1 - y0))
        along.cache[id(points)] = lengths
    lo, hi = 0, len(lengths) - 1
    s = min(max(s, 0.0), lengths[-1])
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if lengths[mid] <= s:
            lo = mid
        else:
            hi = mid
    span = lengths[hi] - lengths[lo]
    f = 0.0 if span == 0 else (s - lengths[lo]) / span
    (x0, y0), (x1, y1) = points[lo], points[hi]
    return x0 + f * (x1 - x0), y0 + f * (y1 - y0), lengths[-1]


along.cache = {}


def write(name, description, points, speed, ramp_s=2.0, sample_s=0.1, mapping=None):
    total = along(points, 0.0)[2]
    # the cruise time so that the ramps (each covering speed * ramp_s / 2) and the cruise add up
    cruise_s = max(0.0, (total - speed * ramp_s) / speed)
    duration = 2 * ramp_s + cruise_s

    def distance(t):
        if t < ramp_s:
            return speed / 2 * (t - ramp_s / math.pi * math.sin(math.pi * t / ramp_s))
        if t < ramp_s + cruise_s:
            return speed * ramp_s / 2 + speed * (t - ramp_s)
        u = min(t - ramp_s - cruise_s, ramp_s)
        return (speed * ramp_s / 2 + speed * cruise_s
                + speed / 2 * (u + ramp_s / math.pi * math.sin(math.pi * u / ramp_s)))

    n = math.ceil(duration / sample_s)
    with open(name, "w") as f:
        for line in description:
            f.write(f"# {line}\n")
        f.write(f"# {total:.3f} m in {n * sample_s:.1f} s at up to {speed} m/s, from rest to rest, "
                f"sampled every {sample_s} s (config/paths/make_paths.py)\n")
        f.write("t,x,y\n")
        for k in range(n + 1):
            t = k * sample_s
            x, y, _ = along(points, distance(min(t, duration)))
            f.write(f"{t:.2f},{x:.6f},{y:.6f}\n")


write("rounded-square.csv",
      ["A 2 m square of point C with corners rounded to 0.4 m, counter-clockwise, back to the start."],
      polyline([("line", 1.2), ("arc", 0.4, math.pi / 2)] * 4), speed=0.2)
write("lane-change.csv",
      ["A lane change of point C: 2 m straight, 0.5 m to the left over 2 m (a cosine), 2 m straight."],
      [(x, 0.0) for x in [i * 0.001 for i in range(2000)]]
      + [(2.0 + u, 0.25 * (1 - math.cos(math.pi * u / 2.0))) for u in [i * 0.001 for i in range(2000)]]
      + [(4.0 + i * 0.001, 0.5) for i in range(2001)], speed=0.25, sample_s=0.05)
write("u-turn.csv",
      ["A U-turn of point C: 2 m straight, a half circle of 0.5 m to the left, 2 m back."],
      polyline([("line", 2.0), ("arc", 0.5, math.pi), ("line", 2.0)]), speed=0.2)
route = []
for i in range(8):
    route += [("line", 60.0), ("arc", 3.0, (1 if i % 2 == 0 else -1) * math.pi / 2)]
    route += [("line", 40.0), ("arc", 3.0, (-1 if i % 2 == 0 else 1) * math.pi / 2)]
write("long-route.csv",
      ["A long route of point C: 8 zigzags of 60 m and 40 m straights joined by 3 m turns (about 0.85 km),",
       "to check memory and precision over time."],
      polyline(route, step=0.01), speed=0.3, sample_s=1.0)
