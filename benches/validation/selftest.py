#!/usr/bin/env python3
"""Known-answer checks of the harness's own measuring code (seconds; no registration):

    target/validation-venv/bin/python benches/validation/selftest.py

* det ∇T of a linear field u = Bx on an oblique, anisotropic, left-handed grid = det(I + B) (the
  raw SimpleITK filter would not give it: it ignores the direction matrix);
* a folding field is counted as folded;
* the nearest-neighbour warp with a displacement field follows T(x) = x + u(x);
* the peer's POINTS replacement keeps cells and data arrays byte for byte;
* the inversion used by the peer on a known smooth transform;
* the masked peer's region box rasterised on an oblique grid (voxel centres inside the LPS box);
* the roi peer's fixed mask: an index box holding every subject voxel the affine maps into the region.
* the landmark tetrahedra are positively oriented.
"""

import os
import sys
import tempfile

import numpy as np
import SimpleITK as sitk

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import compare as C  # noqa: E402
import elastix_peer as P  # noqa: E402

failures = []


def check(name, ok, detail=""):
    print(f"{'ok  ' if ok else 'FAIL'} {name}{': ' + detail if detail else ''}")
    if not ok:
        failures.append(name)


def oblique_grid(n=(10, 11, 12), sp=(1.0, 1.5, 2.0), org=(5.0, -3.0, 2.0)):
    th = np.deg2rad(30)
    rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    D = rz @ rx @ np.diag([1, -1, 1])
    k, j, i = np.meshgrid(range(n[2]), range(n[1]), range(n[0]), indexing="ij")
    idx = np.stack([i, j, k], -1).astype(float)
    X = np.array(org) + (idx * np.array(sp)) @ D.T
    return D, np.array(sp), np.array(org), X


def vector_image(U, D, sp, org):
    img = sitk.GetImageFromArray(U, isVector=True)
    img.SetSpacing(sp.tolist())
    img.SetOrigin(org.tolist())
    img.SetDirection(D.flatten().tolist())
    return img


def main():
    D, sp, org, X = oblique_grid()
    B = np.array([[0.3, 0.2, 0.0], [0.0, -0.1, 0.25], [0.1, 0.0, 0.05]])
    want = np.linalg.det(np.eye(3) + B)
    disp = vector_image(X @ B.T, D, sp, org)
    d = C.det_nonpositive(disp)
    check("det of a linear field on an oblique grid (numpy)", abs(d["numpy_min"] - want) < 1e-6, f"{d['numpy_min']:.6f} vs {want:.6f}")
    rot = sitk.GetImageFromArray((X @ B.T) @ D, isVector=True)
    rot.SetSpacing(sp.tolist())
    inner = sitk.GetArrayFromImage(sitk.DisplacementFieldJacobianDeterminant(rot))[1:-1, 1:-1, 1:-1]
    check("det of a linear field on an oblique grid (filter, inside)", np.allclose(inner, want, atol=1e-6))
    raw = sitk.GetArrayFromImage(sitk.DisplacementFieldJacobianDeterminant(disp))[5, 5, 5]
    check("the raw filter ignores the direction (why the harness rotates)", abs(raw - want) > 0.1, f"{raw:.4f}")

    Bf = np.diag([-1.5, 0.0, 0.0])  # det(I + Bf) = -0.5 everywhere
    d = C.det_nonpositive(vector_image(X @ Bf.T, D, sp, org))
    border = 2 * X.shape[0] * X.shape[1]  # the filter's zero-flux boundary halves ∂u/∂i there: det 0.25
    check("a folding field is counted (numpy: all; filter: all but the two i-border faces)",
          d["numpy_nonpositive"] == d["voxels"] and d["filter_nonpositive"] == d["voxels"] - border,
          f"numpy {d['numpy_nonpositive']}, filter {d['filter_nonpositive']} of {d['voxels']}")

    # warp: labels(x + u(x)); a constant shift of one voxel along the first index axis
    lab = np.zeros(X.shape[:3], np.uint8)
    lab[:, :, 4] = 1
    limg = sitk.GetImageFromArray(lab)
    limg.CopyInformation(disp)
    with tempfile.TemporaryDirectory() as tmp:
        lp = os.path.join(tmp, "lab.nii.gz")
        sitk.WriteImage(limg, lp)
        shift = np.broadcast_to(D[:, 0] * sp[0], X.shape).copy()
        w = C.warp_labels(lp, sitk.Cast(vector_image(shift, D, sp, org), sitk.sitkVectorFloat64), limg)
        check("warp follows T(x) = x + u(x)", w[:, :, 3].all() and w.sum() == lab.sum())

        # POINTS replacement and the landmark tetrahedra
        pts = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, -3.0]])
        mp = os.path.join(tmp, "m.vtk")
        C.write_tet_cloud(mp, pts)
        with open(mp) as f:
            src = f.read()
        new = C.mesh_points(mp) * 2 + 1
        out = os.path.join(tmp, "o.vtk")
        ok = P.replace_points_ascii_vtk(mp, out, new)
        with open(out) as f:
            dst = f.read()
        check("POINTS replaced, the rest byte for byte",
              ok and np.allclose(C.mesh_points(out), new) and dst[dst.index("CELLS"):] == src[src.index("CELLS"):])
        q = C.mesh_points(mp)
        vol = np.linalg.det(np.stack([q[1] - q[0], q[2] - q[0], q[3] - q[0]]))
        check("landmark tetrahedra positively oriented, node 4i = landmark", vol > 0 and np.allclose(q[0::4], pts))

    # inversion on a known transform: T(x) = A x + t + 2 sin(x/15)
    class T:
        A = np.array([[1.05, 0.1, 0.0], [-0.05, 0.95, 0.08], [0.02, 0.0, 1.1]])
        t = np.array([3.0, -4.0, 7.0])

        @classmethod
        def TransformPoint(cls, p):
            p = np.asarray(p)
            return cls.A @ p + cls.t + 2.0 * np.sin(p[::-1] / 15.0)

    ys = np.random.default_rng(0).uniform(-40, 40, (200, 3))
    xs, res, it, nn = P.invert_points(T, T.A, np.zeros(3), T.t, ys)
    back = np.array([T.TransformPoint(x) for x in xs])
    check("inverse at 200 points", res.max() < 1e-4 and np.abs(back - ys).max() < 1e-4,
          f"worst {res.max():.1e} mm, {it} iterations, {nn} by Newton")

    # the masked peer's moving mask: voxel centres inside an LPS box, on the oblique grid above
    lo, hi = np.array([6.0, -8.0, 3.0]), np.array([14.0, 4.0, 18.0])
    m = P.box_mask(X.shape[:3], org, sp, D, lo, hi)
    brute = np.all((X >= lo) & (X <= hi), axis=-1)
    pts = P.grid_points(list(X.shape[:3])[::-1], org, sp, D)  # (i, j, k) order, i slowest
    check("region box rasterised on an oblique grid", m.dtype == np.uint8 and 0 < m.sum() < m.size
          and np.array_equal(m.astype(bool), brute)
          and np.allclose(np.sort(pts, axis=0), np.sort(X.reshape(-1, 3), axis=0)), f"{int(m.sum())} of {m.size} voxels")

    # the roi peer's fixed mask on an oblique 40^3 grid, a rotated and shifted affine
    import itk

    img = itk.image_from_array(np.zeros((40, 40, 40), np.float32))
    img.SetSpacing([1.0, 1.5, 2.0])
    img.SetOrigin([5.0, -3.0, 2.0])
    img.SetDirection(itk.matrix_from_array(np.ascontiguousarray(D)))
    th = np.deg2rad(12)
    Aff = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1.05]])
    cc, tt = np.array([20.0, 10.0, 30.0]), np.array([4.0, -2.0, 6.0])
    lo, hi = np.array([10.0, -20.0, 20.0]), np.array([30.0, 5.0, 45.0])
    fm = P.subject_box_mask(img, Aff, cc, tt, lo, hi)
    Xg = P.grid_points([40, 40, 40], [5.0, -3.0, 2.0], [1.0, 1.5, 2.0], D).reshape(40, 40, 40, 3).transpose(2, 1, 0, 3)
    Yg = (Xg - cc) @ Aff.T + cc + tt
    inside = np.all((Yg >= lo) & (Yg <= hi), axis=-1)
    ks, js, is_ = (np.flatnonzero(fm.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1)))
    box = np.zeros_like(fm)
    box[ks[0] : ks[-1] + 1, js[0] : js[-1] + 1, is_[0] : is_[-1] + 1] = 1
    check("roi fixed mask: a box holding every voxel mapped into the region",
          inside.any() and fm[inside].all() and np.array_equal(fm, box) and fm.sum() < fm.size,
          f"{int(inside.sum())} voxels map inside, mask {int(fm.sum())} of {fm.size}")

    print(f"{10 - len(failures)} passed, {len(failures)} failed")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
