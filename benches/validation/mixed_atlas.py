#!/usr/bin/env python3
"""The mixed-element atlas on the validation set (issue 13's "Done when"): for every tongue case,
`atlasmorph register` with the paper's mixed-element mesh (tet, pyramid, wedge, hex) as the atlas
mesh, then the repaired mesh's figures next to the atlas' from the run's registration.json:
irregular elements before / after repair, Table 2 errors (corner angle > 179.9°, aspect ratio > 1e6)
of the atlas and of the morphed mesh, the largest corner angle, the repair's node moves, FE-ready.

    python3 benches/validation/mixed_atlas.py VALDIR [--bin BIN] [--mesh MESH] [--out DIR] [--cases a,b]

VALDIR: the generator's output (atlas/ + cases/, README.md beside this file). MESH: default
../shared/data/tongue-fe-mesh-mixed/tongue_mixed.vtk (the same frame as the hexahedral atlas).
Standard library only. Exit 1 when a case is not FE-ready (more Table 2 errors than the atlas, or
an irregular element left), 2 on bad arguments.
"""
import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def fail(msg):
    print(f"mixed_atlas.py: {msg}", file=sys.stderr)
    sys.exit(2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("valdir")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "atlasmorph"))
    ap.add_argument("--mesh", default=os.path.join(ROOT, "..", "shared", "data", "tongue-fe-mesh-mixed",
                                                   "tongue_mixed.vtk"))
    ap.add_argument("--out", default=os.path.join(ROOT, "target", "validation-mixed"))
    ap.add_argument("--cases", help="comma-separated subset of case names")
    a = ap.parse_args()
    atlas = os.path.join(a.valdir, "atlas")
    cases_dir = os.path.join(a.valdir, "cases")
    if not os.path.isdir(cases_dir):
        fail(f"{a.valdir} is not a validation set (no cases/ folder)")
    if not os.access(a.bin, os.X_OK):
        fail(f"atlasmorph binary not found or not executable: {a.bin}")
    if not os.path.isfile(a.mesh):
        fail(f"mixed atlas mesh not found: {a.mesh}")
    names = sorted(os.listdir(cases_dir))
    if a.cases:
        want = [s.strip() for s in a.cases.split(",") if s.strip()]
        unknown = sorted(set(want) - set(names))
        if unknown:
            fail(f"unknown case(s): {', '.join(unknown)} (have: {', '.join(names)})")
        names = [n for n in names if n in want]

    os.makedirs(a.out, exist_ok=True)
    rows, bad = [], 0
    for name in names:
        c = os.path.join(cases_dir, name)
        out = os.path.join(a.out, name)
        cmd = [a.bin, "register", "--atlas-image", os.path.join(atlas, "atlas_image.nii.gz"),
               "--atlas-mask", os.path.join(atlas, "atlas_mask.nii.gz"), "--atlas-mesh", a.mesh,
               "--subject", os.path.join(c, "subject.nii.gz"), "--preset", "tongue", "--out", out]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            print(f"{name}: register failed ({p.returncode}): {p.stderr.strip().splitlines()[-1:]}",
                  file=sys.stderr)
            bad += 1
            continue
        with open(os.path.join(out, "registration.json")) as f:
            reg = json.load(f)
        r, v = reg.get("repair") or {}, reg["quality_vs_atlas"]
        row = {"case": name, "wall_s": wall, "repair": r, "vs_atlas": v}
        rows.append(row)
        bad += 0 if v["fe_ready"] else 1
        print(f"{name}: fe_ready {v['fe_ready']} ({wall:.1f} s)", file=sys.stderr)

    def ang(side):
        return "n/a" if side is None else f"{side:.1f}"

    print("| case | irregular before / after repair | corner-angle errors atlas / morphed before / after repair "
          "| max corner angle atlas / morphed (°) | aspect-ratio errors atlas / morphed | nodes moved (surface) "
          "| max move (mm) | FE-ready |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        r, v = row["repair"], row["vs_atlas"]
        print(f"| {row['case']} | {r.get('irregular_before', 'n/a')} / {v['irregular']['morphed']} "
              f"| {v['corner_angle_errors']['atlas']} / {r.get('corner_angle_errors_before', 'n/a')} / "
              f"{v['corner_angle_errors']['morphed']} "
              f"| {ang(v['max_corner_angle_deg']['atlas'])} / {ang(v['max_corner_angle_deg']['morphed'])} "
              f"| {v['aspect_ratio_errors']['atlas']} / {v['aspect_ratio_errors']['morphed']} "
              f"| {r.get('nodes_moved', 0)} ({r.get('surface_nodes_moved', 0)}) | {r.get('max_move_mm', 0.0):.3f} "
              f"| {'yes' if v['fe_ready'] else '**no**'} |")
    with open(os.path.join(a.out, "results.json"), "w") as f:
        json.dump(rows, f, indent=1)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
