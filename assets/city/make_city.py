"""Generate `city.xml`: the urban scene of the relaynet patrol (paper Fig. 8, Mox et al. 2022).

Run `python assets/city/make_city.py` to rewrite `city.xml` next to this file. The layout
is deterministic (fixed seed), so the committed XML is exactly what this script writes.

Layout (metres, x east, y north; see README.md): a street grid with lines every 97.5 m,
x, y in {0, ±97.5, ±195, ±292.5}, on a 620 m ground plane.
- The district |x|, |y| < 195: lawns cut by avenues (x or y in {0, ±97.5}); no buildings,
  so a relay can drive straight to any target in it.
- The ring road on |x| = 195 or |y| = 195: the block the task robots patrol.
- Outside the ring road, every grid cell out to the edge road at ±292.5 is a city block
  with one to three buildings (12-60 m tall) set back 4 m from the curb.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PITCH = 97.5  # m between street centrelines
RING = 2 * PITCH  # 195 m: ring road centreline half-size
EDGE = 3 * PITCH  # 292.5 m: outermost street
GROUND = 310.0  # ground plane half-size (m)
STREET_W = 20.0  # ring road and city streets (m)
AVENUE_W = 16.0  # avenues inside the district (m)
SETBACK = 4.0  # sidewalk between the curb and a facade (m)
SEED = 8  # the paper's Fig. 8
LINES = np.arange(-EDGE, EDGE + 1e-6, PITCH)  # (7,) street centrelines on each axis


def _box(name: str, cls: str, cx: float, cy: float, hx: float, hy: float, z0: float,
         hz: float, material: str) -> str:
    """One box geom whose bottom sits at height z0."""
    return (f'    <geom name="{name}" class="{cls}" pos="{cx:.2f} {cy:.2f} {z0 + hz:.3f}" '
            f'size="{hx:.2f} {hy:.2f} {hz:.3f}" material="{material}"/>')


def _surfaces() -> list[str]:
    """Lawns, avenues and streets: visual-only slabs on the ground plane (robots roll on the plane)."""
    g = []
    inner = RING - STREET_W / 2
    g.append(_box("lawn", "surface", 0, 0, inner, inner, 0.0, 0.0025, "lawn"))
    for k, c in enumerate(LINES):
        inside = abs(c) < RING - 1e-6
        # avenues stay inside the district; streets run the whole grid
        if inside:
            g.append(_box(f"avenue_ns_{k}", "surface", c, 0, AVENUE_W / 2, inner, 0.0, 0.005, "asphalt"))
            g.append(_box(f"avenue_ew_{k}", "surface", 0, c, inner, AVENUE_W / 2, 0.0, 0.005, "asphalt"))
            # outside the district the same line is a city street, north/south and east/west of it
            for sgn, tag in ((1, "n"), (-1, "s")):
                g.append(_box(f"street_{tag}{k}", "surface", c, sgn * (RING + EDGE) / 2, STREET_W / 2,
                              (EDGE - RING) / 2, 0.0, 0.006, "asphalt"))
            for sgn, tag in ((1, "e"), (-1, "w")):
                g.append(_box(f"street_{tag}{k}", "surface", sgn * (RING + EDGE) / 2, c,
                              (EDGE - RING) / 2, STREET_W / 2, 0.0, 0.006, "asphalt"))
        else:
            half = EDGE + STREET_W / 2
            name = "ring" if abs(abs(c) - RING) < 1e-6 else "edge"
            side = "e" if c > 0 else "w"
            g.append(_box(f"{name}_{side}", "surface", c, 0, STREET_W / 2, half, 0.0, 0.006, "asphalt"))
            side = "n" if c > 0 else "s"
            g.append(_box(f"{name}_{side}", "surface", 0, c, half, STREET_W / 2, 0.0, 0.006, "asphalt"))
    return g


def _lots() -> list[tuple[float, float, float, float]]:
    """Building lots (x0, x1, y0, y1): every grid cell outside the district, inside its curbs."""
    lots = []
    m = STREET_W / 2 + SETBACK
    for x0, x1 in zip(LINES[:-1], LINES[1:]):
        for y0, y1 in zip(LINES[:-1], LINES[1:]):
            if max(abs(x0), abs(x1)) <= RING + 1e-6 and max(abs(y0), abs(y1)) <= RING + 1e-6:
                continue  # a district cell: lawn
            lots.append((x0 + m, x1 - m, y0 + m, y1 - m))
    return lots


def _buildings(rng: np.random.Generator) -> list[str]:
    """Split each lot into 1-3 buildings of random height along a random axis."""
    g = []
    k = 0
    for x0, x1, y0, y1 in _lots():
        along_x = bool(rng.integers(0, 2))
        a0, a1 = (x0, x1) if along_x else (y0, y1)
        n = int(rng.integers(1, 4))
        cuts = np.linspace(a0, a1, n + 1)
        for c0, c1 in zip(cuts[:-1], cuts[1:]):
            s0 = c0 + (2.5 if c0 > a0 else 0.0)  # 5 m alleys between buildings of a block
            s1 = c1 - (2.5 if c1 < a1 else 0.0)
            height = float(rng.uniform(12.0, 60.0))
            bx0, bx1, by0, by1 = (s0, s1, y0, y1) if along_x else (x0, x1, s0, s1)
            shade = int(rng.integers(0, 3))
            # A static body per building: MuJoCo's broadphase bounds bodies, so a robot is tested
            # only against the buildings near it instead of the whole city's geoms (58 -> 53 µs
            # per step for 10 robots; contacts unchanged).
            box = _box(f"building_{k:02d}", "building", (bx0 + bx1) / 2, (by0 + by1) / 2,
                       (bx1 - bx0) / 2, (by1 - by0) / 2, 0.0, height / 2, f"facade{shade}")
            g += [f'    <body name="building_{k:02d}">', "  " + box, "    </body>"]
            k += 1
    return g


def city_xml() -> str:
    """The whole MJCF text of the city (no robots: sim/world/scene.py attaches those)."""
    rng = np.random.default_rng(SEED)
    lines = [
        "<!-- Generated by make_city.py; edit that script, not this file. -->",
        '<mujoco model="city">',
        '  <compiler angle="radian" autolimits="true"/>',
        "",
        '  <option integrator="implicitfast" timestep="0.01"/>',
        "",
        f'  <statistic center="0 0 0" extent="{GROUND:.0f}"/>',
        "",
        "  <visual>",
        '    <headlight diffuse="0.5 0.5 0.5" ambient="0.35 0.35 0.35" specular="0 0 0"/>',
        '    <global azimuth="45" elevation="-35" offwidth="1280" offheight="960"/>',
        '    <map znear="0.0005" zfar="6"/>',
        "  </visual>",
        "",
        "  <default>",
        '    <default class="city">',
        '      <default class="surface">',
        '        <geom type="box" contype="0" conaffinity="0" group="2"/>',
        "      </default>",
        '      <default class="building">',
        '        <geom type="box" group="1" friction="0.8 0.005 0.0001"/>',
        "      </default>",
        "    </default>",
        "  </default>",
        "",
        "  <asset>",
        '    <texture type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.1 0.15 0.25" '
        'width="512" height="3072"/>',
        '    <texture type="2d" name="ground" builtin="checker" mark="edge" rgb1="0.42 0.42 0.4" '
        'rgb2="0.38 0.38 0.36" markrgb="0.5 0.5 0.5" width="300" height="300"/>',
        '    <material name="ground" texture="ground" texuniform="true" texrepeat="0.1 0.1"/>',
        '    <material name="lawn" rgba="0.3 0.48 0.26 1"/>',
        '    <material name="asphalt" rgba="0.18 0.18 0.2 1"/>',
        '    <material name="facade0" rgba="0.72 0.68 0.62 1"/>',
        '    <material name="facade1" rgba="0.55 0.58 0.64 1"/>',
        '    <material name="facade2" rgba="0.8 0.76 0.7 1"/>',
        "  </asset>",
        "",
        "  <worldbody>",
        '    <light name="sun" directional="true" pos="0 0 500" dir="-0.3 -0.4 -1" '
        'diffuse="0.55 0.55 0.5" castshadow="false"/>',
        '    <light name="fill" directional="true" pos="0 0 500" dir="0.4 0.3 -1" '
        'diffuse="0.25 0.25 0.3" castshadow="false"/>',
        f'    <geom name="ground" type="plane" size="{GROUND:.0f} {GROUND:.0f} 0.5" material="ground" '
        'friction="1.0 0.005 0.0001"/>',
        '    <camera name="overview" pos="0 0 760" xyaxes="1 0 0 0 1 0" fovy="45"/>',
        '    <camera name="oblique" pos="0 -560 420" xyaxes="1 0 0 0 0.6 0.8" fovy="50"/>',
        '    <body name="city" childclass="city">',
    ]
    lines += _surfaces()
    lines += _buildings(rng)
    lines += ["    </body>", "  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


def main() -> None:
    """Write city.xml beside this script."""
    out = Path(__file__).with_name("city.xml")
    out.write_text(city_xml())
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
