#!/usr/bin/env python3
"""elastix peer of `atlasmorph register` (validation harness, issue 9).

    elastix_peer.py CASE_DIR ATLAS_DIR OUT_DIR [--variant defaults|masked|masked-init|roi]

CASE_DIR holds subject.nii.gz (+ subject_mask.nii.gz), ATLAS_DIR atlas_image.nii.gz, atlas_mesh.vtk
(legacy VTK, LPS mm) and optionally atlas_mask.nii.gz. All world coordinates are LPS mm (ITK).

What it does, with itk-elastix's Python API:
  * fixed = subject, moving = atlas image; elastix's *default* parameter maps
    GetDefaultParameterMap('affine') then GetDefaultParameterMap('bspline', 4, 20.0): Mattes mutual
    information (+ the default map's bending-energy term), 4 resolutions, adaptive stochastic
    gradient descent. The default B-spline map's final grid is 10 mm; the issue compares against a
    20 mm final grid, so FinalGridSpacingInPhysicalUnits = 20 is set explicitly (env
    ELASTIX_FINAL_GRID_MM overrides it). WriteResultImage = false in both maps, so that the timed
    call is the registration alone (no result-image resampling); CheckNumberOfSamples = false (the
    subjects' fields of view are far larger than the atlas: see below); nothing else is changed.
    No masks (variant "defaults", the default).
  * --variant masked: the same maps plus a moving mask equal to the region atlasmorph's non-rigid
    stages use: the atlas mesh's LPS bounding box widened by ROI_MARGIN_MM (20, atlasmorph's tongue
    preset), rasterised on the atlas image grid (voxel centres inside the box), used by both maps,
    ErodeMask false. --variant masked-init: masked, plus AutomaticTransformInitialization true
    (GeometricalCenter) in the affine map. --variant roi: masked, plus a fixed mask: a first call
    (the affine map alone, moving mask) places the region in the subject, and the subject's index
    box covering its preimage (as atlasmorph crops the subject) is the fixed mask of the main call
    (both maps); registration_s is the sum of both calls. The variant is in elastix.json.
    ELASTIX_NO_BENDING_ENERGY=1 drops the default B-spline map's bending-energy term (MI alone).
  * the registration call alone is timed (time.perf_counter) -> elastix.json "registration_s".
  * T (subject -> atlas, elastix's combined transform, evaluated exactly with TransformPoint) is
    inverted at every atlas mesh node y: x0 = affine^-1(y), then x <- x - A^-1 (T(x) - y) (A = the
    affine's linear part); a point that has not converged after 60 steps switches to Newton with a
    finite-difference Jacobian. Stops at |T(x) - y| < 1e-4 mm (fails above 1e-3 mm); the worst
    residual is reported.
  * writes: mesh.vtk (atlas_mesh.vtk with its POINTS replaced: same cells and data, byte for byte), nodes.csv (x,y,z),
    warped_atlas_mask.nii.gz (transformix, FinalBSplineInterpolationOrder 0 = nearest neighbour,
    on the subject grid), displacement.nii.gz (transformix ComputeDeformationField: u with
    T(x) = x + u(x), LPS components, float32 vector image as ITK writes it),
    TransformParameters.{0,1}.txt, elastix.json (figures), nodes_affine.csv (the nodes through the
    exact inverse of the affine stage alone: where the affine stage left them), moving_mask.nii.gz
    (masked variants).
  * optional CASE_DIR/fixed_points.csv (x,y,z LPS mm): T applied exactly -> fixed_points_T.csv
    (used by the lung pair's landmark error).
"""

import contextlib
import csv
import io
from importlib.metadata import version as pkg_version
import json
import os
import shutil
import sys
import tempfile
import time


def fail(msg, code=2):
    print(f"elastix_peer: {msg}", file=sys.stderr)
    sys.exit(code)


def read_csv_points(path):
    import numpy as np

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip().lower() for c in rows[0][:3]] != ["x", "y", "z"]:
        fail(f"{path}: expected a header line 'x,y,z'")
    try:
        pts = np.array([[float(v) for v in r[:3]] for r in rows[1:] if r], dtype=float)
    except ValueError as e:
        fail(f"{path}: {e}")
    return pts.reshape(-1, 3)


def write_csv_points(path, pts):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["x", "y", "z"])
        for p in pts:
            w.writerow([f"{v:.6f}" for v in p])


def replace_points_ascii_vtk(src, dst, pts):
    """Copy an ASCII legacy VTK file with its POINTS section replaced by pts (everything else, cells
    and data arrays, byte for byte). False if src is not ASCII legacy VTK with len(pts) points."""
    with open(src, "rb") as f:
        lines = f.read().split(b"\n")
    if len(lines) < 4 or lines[2].strip().upper() != b"ASCII":
        return False
    for n, line in enumerate(lines):
        tok = line.split()
        if tok and tok[0].upper() == b"POINTS":
            if int(tok[1]) != len(pts):
                return False
            need, end = 3 * len(pts), n + 1
            while need > 0 and end < len(lines):
                need -= len(lines[end].split())
                end += 1
            if need != 0:
                return False
            body = [f"POINTS {len(pts)} double".encode()]
            body += [f"{p[0]:.9g} {p[1]:.9g} {p[2]:.9g}".encode() for p in pts]
            with open(dst, "wb") as f:
                f.write(b"\n".join(lines[:n] + body + lines[end:]))
            return True
    return False


def affine_of(pmap):
    """(A, c, t) of an elastix AffineTransform map: T_A(x) = A (x - c) + c + t."""
    import numpy as np

    p = [float(v) for v in pmap["TransformParameters"]]
    c = np.array([float(v) for v in pmap["CenterOfRotationPoint"]])
    return np.array(p[:9]).reshape(3, 3), c, np.array(p[9:12])


# Peer variants (label -> what differs from the default maps). "defaults" is the peer.
VARIANTS = {
    "defaults": "default affine + B-spline maps, no masks",
    "masked": "default maps + moving mask (atlas mesh box + 20 mm), ErodeMask false",
    "masked-init": "default maps + moving mask (atlas mesh box + 20 mm), ErodeMask false, "
    "AutomaticTransformInitialization true (GeometricalCenter) in the affine map",
    "roi": "masked, plus a fixed mask: the subject box that a first masked affine-only call maps onto "
    "the region (atlasmorph's crop); two calls, both timed",
}
# atlasmorph's tongue preset: the non-rigid stages run on the mesh's bounding box widened by this.
ROI_MARGIN_MM = 20.0


def box_mask(shape_kji, origin, spacing, direction, lo, hi):
    """uint8 array (k, j, i): 1 where the voxel centre's world point (LPS mm) is inside [lo, hi]."""
    import numpy as np

    D = np.asarray(direction, dtype=float).reshape(3, 3)
    out = np.empty(shape_kji, dtype=np.uint8)
    j, i = np.meshgrid(np.arange(shape_kji[1]), np.arange(shape_kji[2]), indexing="ij")
    for k in range(shape_kji[0]):  # one slice at a time (the atlas has millions of voxels)
        idx = np.stack([i, j, np.full_like(i, k)], -1).astype(float) * np.asarray(spacing, dtype=float)
        x = np.asarray(origin, dtype=float) + idx @ D.T
        out[k] = np.all((x >= lo) & (x <= hi), axis=-1)
    return out


def grid_points(size, origin, spacing, direction, stride=1):
    """World points (LPS mm, rows) of every stride-th voxel centre along each axis of a grid."""
    import numpy as np

    grids = np.meshgrid(*[np.arange(0, n, stride) for n in size], indexing="ij")
    idx = np.stack([g.ravel() for g in grids], -1).astype(float)
    return np.asarray(origin, dtype=float) + (idx * np.asarray(spacing, dtype=float)) @ np.asarray(direction).T


def affine_overlap(fixed, moving, A, c, t, roi_box, stride=4):
    """Share of the fixed image's voxel centres (every stride-th) that the affine stage's
    T_A(x) = A (x - c) + c + t maps into the atlas image buffer, and into the region of interest
    box: at most these shares of elastix's random fixed samples can count (without / with the
    moving mask) once the affine has converged."""
    import itk
    import numpy as np

    x = grid_points([int(v) for v in fixed.GetLargestPossibleRegion().GetSize()], list(fixed.GetOrigin()),
                    list(fixed.GetSpacing()), itk.array_from_matrix(fixed.GetDirection()), stride)
    y = (x - c) @ A.T + c + t
    Dm = itk.array_from_matrix(moving.GetDirection())
    q = ((y - np.asarray(moving.GetOrigin())) @ Dm) / np.asarray(moving.GetSpacing())  # continuous index
    n = np.asarray([int(v) for v in moving.GetLargestPossibleRegion().GetSize()])
    r = {"fixed_fraction_in_atlas": float(np.all((q >= 0) & (q <= n - 1), axis=1).mean())}
    lo, hi = roi_box
    r["fixed_fraction_in_roi"] = float(np.all((y >= lo) & (y <= hi), axis=1).mean())
    return r


def subject_box_mask(fixed, A, c, t, lo, hi):
    """uint8 array (k, j, i) on the fixed grid: the index box covering the preimage of the atlas box
    [lo, hi] under T_A(x) = A (x - c) + c + t, as atlasmorph crops the subject (crop_to_region)."""
    import itk
    import numpy as np

    corners = np.array([[(lo, hi)[(n >> a) & 1][a] for a in range(3)] for n in range(8)])
    x = (corners - c - t) @ np.linalg.inv(A).T + c
    D = itk.array_from_matrix(fixed.GetDirection())
    q = ((x - np.asarray(fixed.GetOrigin())) @ D) / np.asarray(fixed.GetSpacing())
    size = np.array([int(v) for v in fixed.GetLargestPossibleRegion().GetSize()])
    a = np.clip(np.floor(q.min(axis=0)), 0, size - 1).astype(int)
    b = np.clip(np.ceil(q.max(axis=0)), 0, size - 1).astype(int)
    m = np.zeros(tuple(size[::-1]), dtype=np.uint8)
    m[a[2] : b[2] + 1, a[1] : b[1] + 1, a[0] : b[0] + 1] = 1
    return m


def invert_points(T, A, c, t, ys, tol=1e-4, fixed_point_steps=60, newton_steps=30):
    """x with T(x) = y for every row y of ys (T exact via TransformPoint). Returns
    (xs, residuals, iterations used at most, number of points that needed Newton)."""
    import numpy as np

    Ainv = np.linalg.inv(A)
    ev = lambda x: np.array(T.TransformPoint([float(x[0]), float(x[1]), float(x[2])]))
    xs = np.empty_like(ys)
    res = np.empty(len(ys))
    max_it, n_newton = 0, 0
    for n, y in enumerate(ys):
        x = Ainv @ (y - c - t) + c  # inverse of the affine alone
        r = ev(x) - y
        it = 0
        while np.linalg.norm(r) >= tol and it < fixed_point_steps:
            x = x - Ainv @ r
            r = ev(x) - y
            it += 1
        if np.linalg.norm(r) >= tol:
            n_newton += 1
            h = 1e-3
            for _ in range(newton_steps):
                if np.linalg.norm(r) < tol:
                    break
                J = np.column_stack([(ev(x + h * e) - ev(x - h * e)) / (2 * h) for e in np.eye(3)])
                x = x - np.linalg.solve(J, r)
                r = ev(x) - y
                it += 1
        xs[n] = x
        res[n] = np.linalg.norm(r)
        max_it = max(max_it, it)
    return xs, res, max_it, n_newton



def timed_call(reg, po, out_dir, what):
    """Run one elastix registration call with parameter object `po`, logging to `out_dir`; its
    seconds (the call alone)."""
    reg.SetParameterObject(po)
    reg.SetLogToConsole(False)
    reg.SetLogToFile(True)
    reg.SetOutputDirectory(out_dir)
    t0 = time.perf_counter()
    try:
        reg.UpdateLargestPossibleRegion()
    except Exception as e:  # noqa: BLE001
        fail(f"{what} failed (see {out_dir}/elastix.log): {str(e).strip().splitlines()[-1]}", 1)
    return time.perf_counter() - t0

def main(argv):
    usage = "usage: elastix_peer.py CASE_DIR ATLAS_DIR OUT_DIR [--variant " + "|".join(VARIANTS) + "]"
    if len(argv) > 1 and argv[1] in ("-h", "--help"):
        print(__doc__.split("\n\n")[1], end="")
        fail(usage)
    args, variant = list(argv[1:]), "defaults"
    if "--variant" in args:
        n = args.index("--variant")
        if n + 1 >= len(args):
            fail(usage)
        variant = args[n + 1]
        del args[n : n + 2]
    if len(args) != 3:
        fail(usage)
    if variant not in VARIANTS:
        fail(f"unknown variant {variant!r} (have: {', '.join(VARIANTS)})")
    case_dir, atlas_dir, out_dir = args
    need = {
        "subject": os.path.join(case_dir, "subject.nii.gz"),
        "atlas image": os.path.join(atlas_dir, "atlas_image.nii.gz"),
        "atlas mesh": os.path.join(atlas_dir, "atlas_mesh.vtk"),
    }
    for what, p in need.items():
        if not os.path.isfile(p):
            fail(f"{what} not found: {p}")
    atlas_mask_path = os.path.join(atlas_dir, "atlas_mask.nii.gz")
    os.makedirs(out_dir, exist_ok=True)

    import numpy as np
    import itk
    import meshio

    final_grid = float(os.environ.get("ELASTIX_FINAL_GRID_MM", "20"))
    try:
        fixed = itk.imread(need["subject"], itk.F)
        moving = itk.imread(need["atlas image"], itk.F)
    except Exception as e:  # noqa: BLE001 - one line for the user
        fail(f"cannot read an image: {str(e).strip().splitlines()[-1] if str(e).strip() else e}")
    try:
        mesh = meshio.read(need["atlas mesh"])
    except Exception as e:  # noqa: BLE001
        fail(f"{need['atlas mesh']}: {e}")
    nodes_csv = os.path.join(atlas_dir, "atlas_nodes.csv")
    if os.path.isfile(nodes_csv):
        csv_nodes = read_csv_points(nodes_csv)
        if csv_nodes.shape != mesh.points.shape or np.abs(csv_nodes - mesh.points).max() > 1e-3:
            fail(f"{nodes_csv} does not match the points of {need['atlas mesh']}")

    po = itk.ParameterObject.New()
    pm_affine = po.GetDefaultParameterMap("affine")
    pm_bspline = po.GetDefaultParameterMap("bspline", 4, final_grid)
    for pm in (pm_affine, pm_bspline):
        pm["WriteResultImage"] = ["false"]
        # The subjects' fields of view are much larger than the atlas (as real scans are): at the
        # start only ~10 % of the fixed samples map into the atlas, and the default check (at
        # least 25 %) aborts with "Too many samples map outside moving image buffer". The check
        # changes nothing else: where the default map runs, it runs identically with it off.
        pm["CheckNumberOfSamples"] = ["false"]
    mi_only = os.environ.get("ELASTIX_NO_BENDING_ENERGY", "") not in ("", "0")
    if mi_only:  # the default B-spline map without its TransformBendingEnergyPenalty (about 5x faster)
        pm_bspline["Metric"] = ["AdvancedMattesMutualInformation"]
        pm_bspline["Registration"] = ["MultiResolutionRegistration"]
        for k in ("Metric0Weight", "Metric1Weight"):
            pm_bspline.erase(k) if hasattr(pm_bspline, "erase") else pm_bspline.pop(k, None)
    masked = variant in ("masked", "masked-init", "roi")
    if masked:
        for pm in (pm_affine, pm_bspline):
            pm["ErodeMask"] = ["false"]
    if variant == "masked-init":
        pm_affine["AutomaticTransformInitialization"] = ["true"]
    po.AddParameterMap(pm_affine)
    po.AddParameterMap(pm_bspline)

    reg = itk.ElastixRegistrationMethod.New(fixed, moving)
    roi = None
    # atlasmorph's region: the mesh's bounding box (LPS mm) widened by the margin, in the atlas frame.
    lo = np.asarray(mesh.points, dtype=float).min(axis=0) - ROI_MARGIN_MM
    hi = np.asarray(mesh.points, dtype=float).max(axis=0) + ROI_MARGIN_MM
    if masked:
        shape_kji = tuple(int(v) for v in reversed(moving.GetLargestPossibleRegion().GetSize()))
        mm = box_mask(shape_kji, list(moving.GetOrigin()), list(moving.GetSpacing()),
                      itk.array_from_matrix(moving.GetDirection()), lo, hi)
        if not mm.any():
            fail("the atlas mesh's box does not meet the atlas image", 1)
        mask_img = itk.image_from_array(mm)
        mask_img.CopyInformation(moving)
        itk.imwrite(mask_img, os.path.join(out_dir, "moving_mask.nii.gz"), compression=True)
        reg.SetMovingMask(mask_img)
        roi = {"lo_mm": lo.tolist(), "hi_mm": hi.tolist(), "margin_mm": ROI_MARGIN_MM,
               "voxels": int(mm.sum()), "fraction_of_atlas": float(mm.mean())}
    first_call_s = 0.0
    if variant == "roi":
        # A first call, the affine map alone with the moving mask, places the region in the subject;
        # the subject box covering it becomes the fixed mask of the main call (both maps).
        pre_dir = os.path.join(out_dir, "roi_affine")
        os.makedirs(pre_dir, exist_ok=True)
        po0 = itk.ParameterObject.New()
        po0.AddParameterMap(pm_affine)
        reg0 = itk.ElastixRegistrationMethod.New(fixed, moving)
        reg0.SetMovingMask(mask_img)
        first_call_s = timed_call(reg0, po0, pre_dir, "elastix (first, affine call)")
        A0, c0, t0_ = affine_of(reg0.GetTransformParameterObject().GetParameterMap(0))
        fm = subject_box_mask(fixed, A0, c0, t0_, lo, hi)
        fmask_img = itk.image_from_array(fm)
        fmask_img.CopyInformation(fixed)
        itk.imwrite(fmask_img, os.path.join(out_dir, "fixed_mask.nii.gz"), compression=True)
        reg.SetFixedMask(fmask_img)
        roi["fixed_mask_voxels"] = int(fm.sum())
        roi["fixed_mask_fraction_of_subject"] = float(fm.mean())
        roi["first_call_s"] = first_call_s
    registration_s = timed_call(reg, po, out_dir, "elastix") + first_call_s

    tpo = reg.GetTransformParameterObject()  # elastix wrote TransformParameters.{0,1}.txt into out_dir
    T = reg.GetCombinationTransform()
    A, c, t = affine_of(tpo.GetParameterMap(0))
    overlap = affine_overlap(fixed, moving, A, c, t, (lo, hi))

    # Mesh nodes through the exact inverse.
    t1 = time.perf_counter()
    ys = np.asarray(mesh.points, dtype=float)
    xs, res, max_it, n_newton = invert_points(T, A, c, t, ys)
    inverse_s = time.perf_counter() - t1
    mesh_out = os.path.join(out_dir, "mesh.vtk")
    if not replace_points_ascii_vtk(need["atlas mesh"], mesh_out, xs):
        # not an ASCII legacy file: meshio writes it (its data arrays may use VTK 5.1 type names)
        moved = meshio.Mesh(xs, mesh.cells, point_data=mesh.point_data, cell_data=mesh.cell_data)
        with contextlib.redirect_stderr(io.StringIO()):  # "VTK ASCII files are only meant for debugging"
            try:
                meshio.write(mesh_out, moved, file_format="vtk", binary=False)
            except Exception:  # noqa: BLE001 - data arrays meshio cannot write: keep points + cells
                meshio.write(mesh_out, meshio.Mesh(xs, mesh.cells), file_format="vtk", binary=False)
    write_csv_points(os.path.join(out_dir, "nodes.csv"), xs)
    # Where the affine stage alone left the nodes (its exact inverse): the affine's share of the error.
    write_csv_points(os.path.join(out_dir, "nodes_affine.csv"), (ys - c - t) @ np.linalg.inv(A).T + c)

    # Dense outputs on the subject grid (transformix).
    t2 = time.perf_counter()
    tpo_nn = itk.ParameterObject.New()
    for i in range(tpo.GetNumberOfParameterMaps()):
        m = tpo.GetParameterMap(i)
        m["FinalBSplineInterpolationOrder"] = ["0"]
        m["DefaultPixelValue"] = ["0"]
        tpo_nn.AddParameterMap(m)
    if os.path.isfile(atlas_mask_path):
        amask = itk.imread(atlas_mask_path, itk.F)
    else:  # the deformation field alone still needs a moving image
        amask = moving
    tx = itk.TransformixFilter.New(amask)
    tx.SetTransformParameterObject(tpo_nn)
    tx.ComputeDeformationFieldOn()
    tx.SetLogToConsole(False)
    # transformix also writes deformationField.nii (uncompressed) into its output directory, the
    # current one by default: give it a scratch folder and delete that.
    scratch = tempfile.mkdtemp(prefix="transformix-", dir=out_dir)
    tx.SetOutputDirectory(scratch)
    try:
        tx.Update()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    field = tx.GetOutputDeformationField()
    if os.path.isfile(atlas_mask_path):
        wm = (itk.array_view_from_image(tx.GetOutput()) > 0.5).astype(np.uint8)
        wimg = itk.image_from_array(wm)
        wimg.CopyInformation(fixed)
        itk.imwrite(wimg, os.path.join(out_dir, "warped_atlas_mask.nii.gz"), compression=True)
    fa = itk.array_from_image(field)  # (k, j, i, 3)
    if fa.ndim != 4 or fa.shape[3] != 3:
        fail(f"transformix returned a deformation field of shape {fa.shape}", 1)
    itk.imwrite(field, os.path.join(out_dir, "displacement.nii.gz"), compression=True)
    dense_s = time.perf_counter() - t2

    # The written field against the exact transform at sampled voxels.
    rng = np.random.default_rng(0)
    shape = fa.shape[:3]  # (k, j, i)
    worst_field = 0.0
    for _ in range(2000):
        k, j, i = (int(rng.integers(0, s)) for s in shape)
        p = np.array(fixed.TransformIndexToPhysicalPoint([i, j, k]))
        worst_field = max(worst_field, float(np.linalg.norm(np.array(T.TransformPoint(p.tolist())) - p - fa[k, j, i])))

    fixed_pts = os.path.join(case_dir, "fixed_points.csv")
    if os.path.isfile(fixed_pts):
        pts = read_csv_points(fixed_pts)
        write_csv_points(
            os.path.join(out_dir, "fixed_points_T.csv"), [np.array(T.TransformPoint(p.tolist())) for p in pts]
        )

    summary = {
        "tool": "elastix",
        "itk_elastix_version": pkg_version("itk-elastix"),
        "itk_version": pkg_version("itk"),
        "variant": variant,
        "variant_description": VARIANTS[variant],
        "parameter_maps": "GetDefaultParameterMap('affine'), GetDefaultParameterMap('bspline', 4, "
        f"{final_grid:g}); WriteResultImage false, CheckNumberOfSamples false"
        + ("; moving mask, ErodeMask false" if masked else "")
        + ("; AutomaticTransformInitialization true (affine)" if variant == "masked-init" else "")
        + ("; fixed mask from a first masked affine call" if variant == "roi" else "")
        + ("; B-spline metric: Mattes MI only (no bending energy)" if mi_only else ""),
        "moving_mask": roi,
        "affine_overlap": overlap,
        "bending_energy_penalty": not mi_only,
        "final_grid_spacing_mm": final_grid,
        "registration_s": registration_s,
        "inverse_s": inverse_s,
        "dense_outputs_s": dense_s,
        "nodes": int(len(ys)),
        "worst_inversion_residual_mm": float(res.max()) if len(res) else 0.0,
        "inversion_max_iterations": int(max_it),
        "inversion_points_needing_newton": int(n_newton),
        "dense_field_error_mm": worst_field,
        "affine_matrix": A.tolist(),
    }
    with open(os.path.join(out_dir, "elastix.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(
        f"elastix: registration {registration_s:.2f} s, {len(ys)} nodes inverted "
        f"(worst |T(x)-y| {summary['worst_inversion_residual_mm']:.2e} mm, {n_newton} by Newton), "
        f"field vs T {worst_field:.2e} mm -> {out_dir}"
    )
    if len(res) and res.max() >= 1e-3:
        fail(f"inversion did not converge at {(res >= 1e-3).sum()} nodes (worst {res.max():.3g} mm)", 1)


if __name__ == "__main__":
    main(sys.argv)
