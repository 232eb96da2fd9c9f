#!/usr/bin/env python3
"""Side-by-side validation harness: atlasmorph vs elastix (issue 9). Run it through compare.sh.

    compare.py --bin ATLASMORPH [--valdir VALDIR] [--out OUT] [--cases a,b] [--skip-elastix]
               [--no-real] [--reuse-atlasmorph] [--elastix-variant defaults,masked,...]

For every tongue case in VALDIR/cases/<name>/ (layout in README.md) and the two real pairs ("lung",
"brain", from ../shared/data), one after the other in this one run: `atlasmorph register`, then
elastix_peer.py. Prints markdown tables and writes OUT/RESULTS.md and OUT/results.json.
Every figure that both tools have is computed by the same code here from the files each tool wrote.
"""

import argparse
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SHARED = os.environ.get("VALIDATION_SHARED_DATA", os.path.join(os.path.dirname(ROOT), "shared", "data"))
PEER = os.path.join(HERE, "elastix_peer.py")
REAL = ("lung", "brain")
sys.path.insert(0, HERE)
from elastix_peer import VARIANTS  # noqa: E402 - the peer's variants (it imports ITK lazily)


def fail(msg, code=2):
    print(f"compare: {msg}", file=sys.stderr)
    sys.exit(code)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# Reading what the tools wrote


def read_points_csv(path):
    import numpy as np

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip().lower() for c in rows[0][:3]] != ["x", "y", "z"]:
        fail(f"{path}: expected a header line 'x,y,z'")
    return np.array([[float(v) for v in r[:3]] for r in rows[1:] if r], dtype=float).reshape(-1, 3)


def write_points_csv(path, pts):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z"])
        for p in pts:
            w.writerow([f"{v:.6f}" for v in p])


def mesh_points(path):
    import numpy as np
    import meshio

    try:
        return np.asarray(meshio.read(path).points, dtype=float)
    except Exception:  # noqa: BLE001 - fall back to the POINTS section of an ASCII legacy file
        with open(path, "rb") as f:
            toks = f.read().split()
        for i, t in enumerate(toks):
            if t == b"POINTS":
                n = int(toks[i + 1])
                return np.array([float(v) for v in toks[i + 3 : i + 3 + 3 * n]]).reshape(n, 3)
        fail(f"{path}: no POINTS section")


def read_mask(path, reference=None):
    import numpy as np
    import SimpleITK as sitk

    img = sitk.ReadImage(path)
    if reference is not None:
        check_same_grid(img, reference, path)
    return sitk.GetArrayFromImage(img) > 0.5


def check_same_grid(img, ref, what):
    import numpy as np

    ok = (
        img.GetSize() == ref.GetSize()
        and np.allclose(img.GetSpacing(), ref.GetSpacing(), atol=1e-4)
        and np.allclose(img.GetOrigin(), ref.GetOrigin(), atol=1e-3)
        and np.allclose(img.GetDirection(), ref.GetDirection(), atol=1e-4)
    )
    if not ok:
        fail(f"{what}: not on the subject grid")


def dice(a, b):
    import numpy as np

    s = int(a.sum()) + int(b.sum())
    return 2.0 * int(np.logical_and(a, b).sum()) / s if s else float("nan")


def read_displacement(path):
    """The displacement u (T(x) = x + u(x), LPS mm) as a SimpleITK float64 vector image."""
    import SimpleITK as sitk

    img = sitk.ReadImage(path)
    if img.GetNumberOfComponentsPerPixel() != 3 or img.GetDimension() != 3:
        fail(f"{path}: not a 3-D displacement field with 3 components")
    return sitk.Cast(img, sitk.sitkVectorFloat64)


def det_nonpositive(disp):
    """Voxels with det ∇T ≤ 0 of T(x) = x + u(x), two ways, same code for both tools:

    * SimpleITK DisplacementFieldJacobianDeterminantFilter. It differentiates along the index axes
      and ignores the direction matrix, which is wrong on oblique grids; so the vectors are first
      expressed in the index-axis frame (D^T u) on a grid with identity direction, for which
      det(I + D^T ∂u/∂s) = det(I + ∂u/∂s D^T) = det ∇T exactly. (Its zero-flux boundary halves
      the derivative on the outermost voxels.)
    * numpy: np.gradient (central inside, one-sided on the border), same rotation.
    """
    import numpy as np
    import SimpleITK as sitk

    D = np.array(disp.GetDirection()).reshape(3, 3)
    u = sitk.GetArrayViewFromImage(disp)  # (k, j, i, 3)
    ur = (u @ D).astype(np.float64)  # rows D^T u
    rimg = sitk.GetImageFromArray(ur, isVector=True)
    rimg.SetSpacing(disp.GetSpacing())
    jimg = sitk.DisplacementFieldJacobianDeterminant(rimg)
    jac = sitk.GetArrayFromImage(jimg)  # a copy: a view would outlive the image
    n_filter = int((jac <= 0).sum())
    sp = disp.GetSpacing()
    # J[..., c, a] = ∂(D^T u)_c / ∂s_a, a = index axis i, j, k (numpy axes 2, 1, 0)
    J = np.empty(ur.shape[:3] + (3, 3), dtype=np.float32)
    for a, ax in enumerate((2, 1, 0)):
        if ur.shape[ax] > 1:
            J[..., :, a] = np.gradient(ur, sp[a], axis=ax)
        else:
            J[..., :, a] = 0.0
    J[..., 0, 0] += 1
    J[..., 1, 1] += 1
    J[..., 2, 2] += 1
    det = (J[..., 0, 0] * (J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1])
           - J[..., 0, 1] * (J[..., 1, 0] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 0])
           + J[..., 0, 2] * (J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0]))
    return {
        "filter_nonpositive": n_filter,
        "filter_min": float(jac.min()),
        "numpy_nonpositive": int((det <= 0).sum()),
        "numpy_min": float(det.min()),
        "voxels": int(det.size),
    }


def warp_labels(labels_path, disp, reference):
    """labels(x + u(x)) by nearest neighbour on the displacement's grid (same code for both tools)."""
    import SimpleITK as sitk

    lab = sitk.ReadImage(labels_path)
    field = sitk.Image(disp)  # the transform takes the image over
    tr = sitk.DisplacementFieldTransform(field)
    out = sitk.Resample(lab, reference, tr, sitk.sitkNearestNeighbor, 0, lab.GetPixelID())
    return sitk.GetArrayFromImage(out)


def transform_points(disp, pts):
    """x + u(x) at arbitrary points, u trilinearly interpolated (same code for both tools)."""
    import numpy as np
    import SimpleITK as sitk

    tr = sitk.DisplacementFieldTransform(sitk.Image(disp))
    return np.array([tr.TransformPoint([float(v) for v in p]) for p in pts])


def node_errors(nodes, truth):
    import numpy as np

    if nodes.shape != truth.shape:
        fail(f"node count {len(nodes)} differs from truth {len(truth)}")
    d = np.linalg.norm(nodes - truth, axis=1)
    return float(np.sqrt((d**2).mean())), float(d.max())


# ------------------------------------------------------------------------------------------------
# Running the tools


def run(cmd, log_path, env=None):
    """Run cmd with stdout+stderr to log_path; returns (wall seconds, returncode)."""
    with open(log_path, "w") as f:
        t0 = time.perf_counter()
        p = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        wall = time.perf_counter() - t0
    return wall, p.returncode


def last_line(path):
    try:
        with open(path) as f:
            lines = [l.strip() for l in f if l.strip()]
        return lines[-1] if lines else ""
    except OSError:
        return ""


def run_atlasmorph(binary, case, out, preset, extra=(), reuse=False):
    wall_path = os.path.join(out, "..", "atlasmorph.wall.json")
    if reuse:
        try:
            with open(wall_path) as f:
                wall = json.load(f)["wall_s"]
            with open(os.path.join(out, "registration.json")) as f:
                reg = json.load(f)
            log(f"  atlasmorph: earlier result reused ({wall:.2f} s wall)")
            return {"wall_s": wall, "registration": reg, "reused": True}
        except (OSError, KeyError, ValueError):
            log("  --reuse-atlasmorph: no earlier result: running it")
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(out)
    cmd = [binary, "register", "--atlas-image", case["atlas_image"], "--atlas-mesh", case["atlas_mesh"],
           "--subject", case["subject"], "--preset", preset, "--out", out, *extra]
    if case.get("atlas_mask"):
        cmd += ["--atlas-mask", case["atlas_mask"]]
    if case.get("subject_mask"):
        cmd += ["--subject-mask", case["subject_mask"]]
    log(f"  atlasmorph register --preset {preset} ...")
    wall, rc = run(cmd, os.path.join(out, "..", "atlasmorph.log"))
    if rc != 0:
        log(f"  atlasmorph failed ({rc}): {last_line(os.path.join(out, '..', 'atlasmorph.log'))}")
        return None
    with open(os.path.join(out, "registration.json")) as f:
        reg = json.load(f)
    log(f"  atlasmorph: {wall:.2f} s wall")
    with open(wall_path, "w") as f:
        json.dump({"wall_s": wall, "binary": binary}, f)
    return {"wall_s": wall, "registration": reg}


def inputs_stamp(case, extra=""):
    h = hashlib.sha256()
    for k in sorted(case):
        p = case[k]
        if isinstance(p, str) and os.path.isfile(p):
            st = os.stat(p)
            h.update(f"{k}:{os.path.realpath(p)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    with open(PEER, "rb") as f:
        h.update(f.read())
    h.update(extra.encode())
    return h.hexdigest()


def peer_key(variant):
    """Tool key (results.json, table row, output folder OUT/<case>/<key>/) of an elastix peer variant."""
    return "elastix" if variant == "defaults" else f"elastix-{variant}"


def run_elastix(case, stage_case, stage_atlas, out, skip, variant="defaults"):
    """elastix_peer.py in a fresh process (its own wall time is recorded too); cached per case and
    variant (the variant is part of the inputs' stamp)."""
    stamp = inputs_stamp(case, os.environ.get("ELASTIX_FINAL_GRID_MM", "20") + "|"
                         + os.environ.get("ELASTIX_NO_BENDING_ENERGY", "") + "|variant=" + variant)
    stamp_path = os.path.join(out, "inputs.sha256")
    cached = os.path.isfile(os.path.join(out, "elastix.json")) and os.path.isfile(stamp_path)
    if cached:
        with open(stamp_path) as f:
            cached = f.read().strip() == stamp
    if skip:
        if not cached:
            log(f"  --skip-elastix: no cached {peer_key(variant)} result for these inputs: n/a")
            return None
        log(f"  {peer_key(variant)}: cached result reused")
    else:
        if os.path.isdir(out):
            shutil.rmtree(out)
        os.makedirs(out)
        log(f"  {peer_key(variant)} ({VARIANTS[variant]}) ...")
        log_path = os.path.join(out, "..", f"{peer_key(variant)}.log")
        wall, rc = run([sys.executable, PEER, stage_case, stage_atlas, out, "--variant", variant], log_path)
        if rc != 0:
            log(f"  {peer_key(variant)} failed ({rc}): {last_line(log_path)}")
            return None
        with open(os.path.join(out, "elastix.json")) as f:
            s = json.load(f)
        s["process_wall_s"] = wall
        with open(os.path.join(out, "elastix.json"), "w") as f:
            json.dump(s, f, indent=2)
        with open(stamp_path, "w") as f:
            f.write(stamp)
    with open(os.path.join(out, "elastix.json")) as f:
        s = json.load(f)
    log(f"  {peer_key(variant)}: {s['registration_s']:.2f} s registration (process {s.get('process_wall_s', float('nan')):.1f} s)")
    return s


def quality_irregular(binary, mesh_path, log_path):
    p = subprocess.run([binary, "quality", mesh_path, "--json"], capture_output=True, text=True)
    if p.returncode != 0:
        with open(log_path, "a") as f:
            f.write(p.stderr)
        return None
    return int(json.loads(p.stdout)["irregular"])


def has_repair(binary):
    p = subprocess.run([binary, "repair", "--help"], capture_output=True, text=True)
    return p.returncode == 0


def repair_irregular(binary, mesh_path, out_path, log_path):
    """`atlasmorph repair IN OUT --json`, then the irregular count of OUT by `atlasmorph quality`."""
    p = subprocess.run([binary, "repair", mesh_path, out_path, "--json"], capture_output=True, text=True)
    with open(log_path, "a") as f:
        f.write(p.stdout + p.stderr)
    if p.returncode != 0 or not os.path.isfile(out_path):
        return None
    return quality_irregular(binary, out_path, log_path)


# ------------------------------------------------------------------------------------------------
# Cases


def tongue_cases(valdir):
    import numpy as np

    atlas = os.path.join(valdir, "atlas")
    a = {k: os.path.join(atlas, f) for k, f in
         (("atlas_image", "atlas_image.nii.gz"), ("atlas_mask", "atlas_mask.nii.gz"), ("atlas_mesh", "atlas_mesh.vtk"))}
    for k, p in a.items():
        if not os.path.isfile(p):
            fail(f"{p} not found (is {valdir} a validation set? see README.md)")
    cases_dir = os.path.join(valdir, "cases")
    if not os.path.isdir(cases_dir):
        fail(f"{cases_dir} not found")
    out = []
    for name in sorted(os.listdir(cases_dir)):
        d = os.path.join(cases_dir, name)
        if not os.path.isdir(d):
            continue
        c = dict(a)
        c.update(name=name, kind="tongue", dir=d, atlas_dir=atlas,
                 subject=os.path.join(d, "subject.nii.gz"), subject_mask=os.path.join(d, "subject_mask.nii.gz"),
                 truth=os.path.join(d, "truth_nodes.csv"))
        for k in ("subject", "subject_mask", "truth"):
            if not os.path.isfile(c[k]):
                fail(f"case {name}: {c[k]} not found")
        meta = {}
        if os.path.isfile(os.path.join(d, "case.json")):
            with open(os.path.join(d, "case.json")) as f:
                meta = json.load(f)
        c["meta"] = meta
        out.append(c)
    return out


def write_tet_cloud(path, pts, edge=0.5):
    """Legacy VTK of one small tetrahedron per point (the point is node 4i, positively oriented)."""
    with open(path, "w") as f:
        f.write("# vtk DataFile Version 3.0\nlandmark tetrahedra, LPS mm\nASCII\nDATASET UNSTRUCTURED_GRID\n")
        f.write(f"POINTS {4 * len(pts)} double\n")
        for p in pts:
            for o in ((0, 0, 0), (edge, 0, 0), (0, edge, 0), (0, 0, edge)):
                f.write(f"{p[0] + o[0]:.6f} {p[1] + o[1]:.6f} {p[2] + o[2]:.6f}\n")
        f.write(f"CELLS {len(pts)} {5 * len(pts)}\n")
        for i in range(len(pts)):
            f.write(f"4 {4 * i} {4 * i + 1} {4 * i + 2} {4 * i + 3}\n")
        f.write(f"CELL_TYPES {len(pts)}\n" + "10\n" * len(pts))


def stage(path, target):
    if os.path.lexists(path):
        os.remove(path)
    os.symlink(os.path.abspath(target), path)


def real_case(name, out_root):
    """The lung and brain pairs laid out as a validation case (symlinks + a small mesh) in OUT/_stage."""
    import numpy as np

    st = os.path.join(out_root, "_stage", name)
    atlas = os.path.join(st, "atlas")
    cdir = os.path.join(st, "cases", name)
    os.makedirs(atlas, exist_ok=True)
    os.makedirs(cdir, exist_ok=True)
    if name == "lung":
        src = os.path.join(SHARED, "lung-ct-pair")
        files = {"subject": "lung_baseline_ct.nii.gz", "subject_mask": "lung_baseline_lungmask.nii.gz",
                 "atlas_image": "lung_followup_ct.nii.gz", "atlas_mask": "lung_followup_lungmask.nii.gz",
                 "landmarks": "lung_landmarks_10pairs.json"}
    else:
        src = os.path.join(SHARED, "brain-mri-pair")
        files = {"subject": "vxm_subject_T1.nii.gz", "subject_tissue": "vxm_subject_tissue3.nii.gz",
                 "atlas_image": "icbm152_2009a_sym_T1.nii.gz", "atlas_tissue": "icbm152_2009a_sym_tissue3.nii.gz"}
    for k, f in files.items():
        if not os.path.isfile(os.path.join(src, f)):
            fail(f"{os.path.join(src, f)} not found (set VALIDATION_SHARED_DATA to the shared data folder)")
    c = {"name": name, "kind": name, "dir": cdir, "atlas_dir": atlas, "meta": {}}
    stage(os.path.join(atlas, "atlas_image.nii.gz"), os.path.join(src, files["atlas_image"]))
    stage(os.path.join(cdir, "subject.nii.gz"), os.path.join(src, files["subject"]))
    c["atlas_image"] = os.path.join(atlas, "atlas_image.nii.gz")
    c["subject"] = os.path.join(cdir, "subject.nii.gz")
    if name == "lung":
        stage(os.path.join(atlas, "atlas_mask.nii.gz"), os.path.join(src, files["atlas_mask"]))
        stage(os.path.join(cdir, "subject_mask.nii.gz"), os.path.join(src, files["subject_mask"]))
        c["atlas_mask"] = os.path.join(atlas, "atlas_mask.nii.gz")
        c["subject_mask"] = os.path.join(cdir, "subject_mask.nii.gz")
        with open(os.path.join(src, files["landmarks"])) as f:
            lm = json.load(f)
        fixed = np.array(lm["baseline"]["world_lps_mm"], dtype=float)
        moving = np.array(lm["followup"]["world_lps_mm"], dtype=float)
        c["fixed_landmarks"], c["moving_landmarks"] = fixed, moving
        # The atlas (moving) landmarks as the mesh: register morphs them through T⁻¹ exactly.
        write_tet_cloud(os.path.join(atlas, "atlas_mesh.vtk"), moving)
        write_points_csv(os.path.join(cdir, "fixed_points.csv"), fixed)
        c["fixed_points"] = os.path.join(cdir, "fixed_points.csv")
    else:
        import SimpleITK as sitk

        a = sitk.ReadImage(c["atlas_image"])
        centre = a.TransformContinuousIndexToPhysicalPoint([(s - 1) / 2 for s in a.GetSize()])
        write_tet_cloud(os.path.join(atlas, "atlas_mesh.vtk"), [centre], edge=2.0)
        c["atlas_tissue"] = os.path.join(src, files["atlas_tissue"])
        c["subject_tissue"] = os.path.join(src, files["subject_tissue"])
    c["atlas_mesh"] = os.path.join(atlas, "atlas_mesh.vtk")
    c["stage_case"], c["stage_atlas"] = cdir, atlas
    return c


# ------------------------------------------------------------------------------------------------
# Scoring


def score_common(tool_dir, subject_img, case):
    """Figures computed identically from either tool's output folder."""
    r = {}
    disp_path = os.path.join(tool_dir, "displacement.nii.gz")
    disp = read_displacement(disp_path)
    check_same_grid(disp, subject_img, disp_path)
    r["det"] = det_nonpositive(disp)
    wm_path = os.path.join(tool_dir, "warped_atlas_mask.nii.gz")
    if case.get("subject_mask") and os.path.isfile(wm_path):
        sm = read_mask(case["subject_mask"], subject_img)
        wm = read_mask(wm_path, subject_img)
        r["dice"] = dice(wm, sm)
        # Check of the displacement convention: the atlas mask warped here with the written field.
        own = warp_labels(case["atlas_mask"], disp, subject_img) > 0.5
        r["mask_vs_field_mismatch_voxels"] = int((own != wm).sum())
    return r, disp


def score_case(case, runs, binary, repair_ok):
    """runs: (tool key, output folder, run info or None): "atlasmorph" first, then the peer variants."""
    import numpy as np
    import SimpleITK as sitk

    subject_img = sitk.ReadImage(case["subject"])
    res = {"name": case["name"], "kind": case["kind"], "meta": case.get("meta", {}),
           "tools": [k for k, _, _ in runs]}
    for tool, d, run_info in runs:
        if run_info is None:
            res[tool] = None
            continue
        r, disp = score_common(d, subject_img, case)
        mesh_path = os.path.join(d, "mesh.vtk")
        nodes = mesh_points(mesh_path)
        if tool == "atlasmorph":
            reg = run_info["registration"]
            r["wall_s"] = run_info["wall_s"]
            r["dense_field_error_mm"] = reg.get("dense_field_error_mm")
            r["worst_inversion_residual_mm"] = reg.get("worst_inversion_residual_mm")
            r["irregular_before"] = reg.get("irregular_before_repair")
            with open(os.path.join(d, "quality.json")) as f:
                r["irregular_after"] = json.load(f).get("irregular")
            r["jacobian_own"] = reg.get("jacobian")
            r["timings"] = reg.get("timings")
        else:
            r["variant"] = run_info.get("variant", "defaults")
            r["wall_s"] = run_info["registration_s"]
            r["process_wall_s"] = run_info.get("process_wall_s")
            r["dense_field_error_mm"] = run_info.get("dense_field_error_mm")
            r["worst_inversion_residual_mm"] = run_info.get("worst_inversion_residual_mm")
            lp = os.path.join(d, "quality.log")
            r["irregular_before"] = quality_irregular(binary, mesh_path, lp)
            r["irregular_after"] = (
                repair_irregular(binary, mesh_path, os.path.join(d, "mesh_repaired.vtk"), lp) if repair_ok else None
            )
        if case["kind"] == "tongue":
            truth = read_points_csv(case["truth"])
            r["node_rms_mm"], r["node_max_mm"] = node_errors(nodes, truth)
            aff = os.path.join(d, "nodes_affine.csv")
            if tool != "atlasmorph" and os.path.isfile(aff):  # the affine stage alone (exact inverse)
                r["affine_node_rms_mm"], r["affine_node_max_mm"] = node_errors(read_points_csv(aff), truth)
        elif case["kind"] == "lung":
            fixed, moving = case["fixed_landmarks"], case["moving_landmarks"]
            fwd = transform_points(disp, fixed)  # T(f) from the written field, as tests/lung.rs compares
            r["landmark_error_mm"] = float(np.linalg.norm(fwd - moving, axis=1).mean())
            inv = nodes[0::4]  # T⁻¹(m): the exact inverse, in the subject (fixed) frame
            r["landmark_error_inverse_mm"] = float(np.linalg.norm(inv - fixed, axis=1).mean())
            if tool != "atlasmorph":
                exact = read_points_csv(os.path.join(d, "fixed_points_T.csv"))
                r["landmark_error_exact_T_mm"] = float(np.linalg.norm(exact - moving, axis=1).mean())
            r["landmark_error_identity_mm"] = float(np.linalg.norm(fixed - moving, axis=1).mean())
        elif case["kind"] == "brain":
            subj = sitk.GetArrayFromImage(sitk.ReadImage(case["subject_tissue"]))
            w = warp_labels(case["atlas_tissue"], disp, subject_img)
            r["gm_dice"] = dice(w == 1, subj == 1)
            r["wm_dice"] = dice(w == 2, subj == 2)
            r["mean_dice"] = (r["gm_dice"] + r["wm_dice"]) / 2
        res[tool] = r
    a = res.get("atlasmorph")
    res["time_ratio_over_atlasmorph"] = {
        k: (res[k]["wall_s"] / a["wall_s"] if a and res.get(k) else None) for k in res["tools"] if k != "atlasmorph"
    }
    # (kept for the default peer's readers)
    res["time_ratio_elastix_over_atlasmorph"] = res["time_ratio_over_atlasmorph"].get("elastix")
    return res


# ------------------------------------------------------------------------------------------------
# Tables


def f(v, fmt="{:.2f}"):
    if v is None:
        return "n/a"
    if isinstance(v, float) and v != v:
        return "n/a"
    return fmt.format(v)


def det_str(r):
    d = r["det"]
    s = f"{d['filter_nonpositive']}"
    if d["numpy_nonpositive"] != d["filter_nonpositive"]:
        s += f" (np {d['numpy_nonpositive']})"
    return s


def case_label(c):
    m = c.get("meta") or {}
    bits = [c["name"]]
    if m.get("shape"):
        bits.append("×".join(str(v) for v in m["shape"]))
    sp = m.get("spacing_mm") or m.get("spacing")
    if sp:
        bits.append("×".join(f"{v:g}" for v in sp) + " mm")
    if m.get("orientation"):
        bits.append(str(m["orientation"]))
    if m.get("lesion"):
        bits.append("lesion")
    return ", ".join(bits)


def tables(results):
    out = []
    tongue = [r for r in results if r["kind"] == "tongue"]
    if tongue:
        out.append("| case | tool | node RMS / max (mm) | mask Dice | irregular before / after repair "
                   "| voxels det ∇T ≤ 0 | dense_field_error (mm) | wall (s) | peer / atlasmorph |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        for r in tongue:
            for tool in r["tools"]:
                t = r.get(tool)
                label = case_label(r) if tool == "atlasmorph" else ""
                if t is None:
                    out.append(f"| {label} | {tool} | n/a | n/a | n/a | n/a | n/a | n/a | |")
                    continue
                ratio = "" if tool == "atlasmorph" else f(r["time_ratio_over_atlasmorph"].get(tool))
                out.append(
                    f"| {label} | {tool} | {f(t['node_rms_mm'])} / {f(t['node_max_mm'])} | {f(t.get('dice'), '{:.4f}')} "
                    f"| {f(t['irregular_before'], '{}')} / {f(t['irregular_after'], '{}')} | {det_str(t)} "
                    f"| {f(t['dense_field_error_mm'], '{:.2g}')} | {f(t['wall_s'])} | {ratio} |"
                )
        out.append("")
    for r in results:
        if r["kind"] == "lung":
            out.append("| lung CT pair | landmark error, mean of 10 (mm) | inverse: \\|T⁻¹(m) − f\\| (mm) | lung Dice "
                       "| voxels det ∇T ≤ 0 | dense_field_error (mm) | wall (s) | peer / atlasmorph |")
            out.append("|---|---|---|---|---|---|---|---|")
            for tool in r["tools"]:
                t = r.get(tool)
                if t is None:
                    out.append(f"| {tool} | n/a | n/a | n/a | n/a | n/a | n/a | |")
                    continue
                ratio = "" if tool == "atlasmorph" else f(r["time_ratio_over_atlasmorph"].get(tool))
                out.append(
                    f"| {tool} | {f(t['landmark_error_mm'])} | {f(t['landmark_error_inverse_mm'])} "
                    f"| {f(t.get('dice'), '{:.4f}')} | {det_str(t)} | {f(t['dense_field_error_mm'], '{:.2g}')} "
                    f"| {f(t['wall_s'])} | {ratio} |"
                )
            ident = next((r[k]["landmark_error_identity_mm"] for k in r["tools"] if r.get(k)), None)
            out.append(f"\nLung landmarks before registration: {f(ident)} mm. Landmark error = mean |T(f) − m| "
                       "with T(f) = f + u(f), u trilinear in each tool's written displacement.\n")
        if r["kind"] == "brain":
            out.append("| brain MRI pair | GM Dice | WM Dice | mean | voxels det ∇T ≤ 0 | dense_field_error (mm) "
                       "| wall (s) | peer / atlasmorph |")
            out.append("|---|---|---|---|---|---|---|---|")
            for tool in r["tools"]:
                t = r.get(tool)
                if t is None:
                    out.append(f"| {tool} | n/a | n/a | n/a | n/a | n/a | n/a | |")
                    continue
                ratio = "" if tool == "atlasmorph" else f(r["time_ratio_over_atlasmorph"].get(tool))
                out.append(
                    f"| {tool} | {f(t['gm_dice'], '{:.3f}')} | {f(t['wm_dice'], '{:.3f}')} "
                    f"| {f(t['mean_dice'], '{:.3f}')} | {det_str(t)} | {f(t['dense_field_error_mm'], '{:.2g}')} "
                    f"| {f(t['wall_s'])} | {ratio} |"
                )
            out.append("")
    peers = []
    for r in results:
        peers += [k for k in r["tools"] if k != "atlasmorph" and k not in peers]
    out.append("Peers: " + "; ".join(f"`{peer_key(v)}` = {VARIANTS[v]}" for v in VARIANTS if peer_key(v) in peers)
               + ". Wall of a peer = its registration call alone.")
    return "\n".join(out)


def versions(binary):
    import itk
    import meshio
    import numpy
    import SimpleITK

    try:
        am = subprocess.run([binary, "--version"], capture_output=True, text=True).stdout.strip()
    except OSError:
        am = "?"
    from importlib.metadata import version

    return {
        "atlasmorph": am,
        "itk-elastix": version("itk-elastix"),
        "itk": version("itk"),
        "SimpleITK": SimpleITK.Version_VersionString(),
        "numpy": numpy.__version__,
        "meshio": meshio.__version__,
        "python": sys.version.split()[0],
        "cpus": os.cpu_count(),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bin", required=True, help="atlasmorph binary")
    ap.add_argument("--valdir", help="validation set (atlas/ and cases/); without it only the real pairs")
    ap.add_argument("--out", default=os.path.join(ROOT, "target", "validation-out"))
    ap.add_argument("--cases", help="comma-separated subset of case names (tongue cases, lung, brain)")
    ap.add_argument("--skip-elastix", action="store_true", help="reuse cached elastix results")
    ap.add_argument("--params", help="atlasmorph parameter patch (JSON object) for every case, over its preset")
    ap.add_argument("--no-real", action="store_true", help="skip the lung and brain pairs")
    ap.add_argument("--reuse-atlasmorph", action="store_true",
                    help="reuse the atlasmorph results already in OUT (for re-running elastix alone)")
    ap.add_argument("--elastix-variant", default="defaults",
                    help="comma-separated elastix peer variants, one table row each: " + ", ".join(VARIANTS)
                    + " (default: defaults)")
    args = ap.parse_args()
    variants = [v.strip() for v in args.elastix_variant.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        fail(f"unknown elastix variant(s): {', '.join(bad) or '(none)'} (have: {', '.join(VARIANTS)})")

    if not (os.path.isfile(args.bin) and os.access(args.bin, os.X_OK)):
        fail(f"atlasmorph binary not found or not executable: {args.bin}")
    cases = tongue_cases(args.valdir) if args.valdir else []
    want = set(s.strip() for s in args.cases.split(",") if s.strip()) if args.cases else None
    names = [c["name"] for c in cases] + ([] if args.no_real else list(REAL))
    if want is not None:
        unknown = want - set(names) - set(REAL)
        if unknown:
            fail(f"unknown case(s): {', '.join(sorted(unknown))} (have: {', '.join(names) or 'none'})")
        cases = [c for c in cases if c["name"] in want]
    os.makedirs(args.out, exist_ok=True)
    for name in REAL:
        if (want is None and not args.no_real) or (want is not None and name in want):
            cases.append(real_case(name, args.out))
    if not cases:
        fail("no case to run")
    for c in cases:
        c.setdefault("stage_case", c["dir"])
        c.setdefault("stage_atlas", c["atlas_dir"])

    repair_ok = has_repair(args.bin)
    if not repair_ok:
        log("note: `atlasmorph repair` is not in this binary: elastix's irregular-after-repair is n/a")
    results = []
    for c in cases:
        log(f"case {c['name']}:")
        d = os.path.join(args.out, c["name"])
        os.makedirs(d, exist_ok=True)
        preset = "lung" if c["kind"] == "lung" else "tongue"
        # --no-repair on the real pairs: their "mesh" carries landmarks, whose exact inverse is the point.
        extra = ["--no-repair"] if c["kind"] in REAL else []
        patch = {}
        if args.params:
            with open(args.params) as f:
                patch = json.load(f)
        if c["kind"] == "brain":
            # The brain pair has no FE mesh: its stand-in tetra would make the tongue preset's region of
            # interest (the mesh's neighbourhood) a 40 mm box, so the whole image is registered.
            patch = {**patch, "roi_margin_mm": None}
        if patch:
            path = os.path.join(d, "atlasmorph_params.json")
            with open(path, "w") as f:
                json.dump(patch, f)
            extra += ["--params", path]
        am = run_atlasmorph(args.bin, c, os.path.join(d, "atlasmorph"), preset, extra, args.reuse_atlasmorph)
        runs = [("atlasmorph", os.path.join(d, "atlasmorph"), am)]
        for v in variants:
            out = os.path.join(d, peer_key(v))
            runs.append((peer_key(v), out, run_elastix(c, c["stage_case"], c["stage_atlas"], out, args.skip_elastix, v)))
        r = score_case(c, runs, args.bin, repair_ok)
        results.append(r)
    md = tables(results)
    v = versions(args.bin)
    load = os.getloadavg()
    footer = (f"\n{v['atlasmorph']}; itk-elastix {v['itk-elastix']} (ITK {v['itk']}), SimpleITK "
              f"{v['SimpleITK']}, numpy {v['numpy']}, meshio {v['meshio']}, Python {v['python']}; {v['cpus']} CPUs, "
              f"load average at the end {load[0]:.2f}. Wall: atlasmorph = whole `register` process; elastix = "
              "the registration call alone (affine + B-spline).\n")
    print(md + footer)
    with open(os.path.join(args.out, "RESULTS.md"), "w") as fh:
        fh.write(md + footer)
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump({"versions": v, "load_average": load, "cases": results}, fh, indent=2, default=float)
    log(f"written {os.path.join(args.out, 'RESULTS.md')} and results.json")


if __name__ == "__main__":
    main()
