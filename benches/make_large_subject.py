#!/usr/bin/env python3
"""Benchmark input (issue 4, peak memory): the demo subject resampled (nearest) onto 512x512x72 at
0.5x0.5x2 mm, same centre. Usage: make_large_subject.py demo-inputs/subject.nii.gz big.nii
then: /usr/bin/time -v atlasmorph register --atlas-image demo-inputs/atlas_image.nii.gz \
  --atlas-mesh demo-inputs/atlas_mesh.vtk --subject big.nii --out big-out
(demo-inputs from: atlasmorph demo --inputs-only --out demo-inputs). Standard library only."""
import gzip, struct, array, sys
src = gzip.open(sys.argv[1]).read()
nx, ny, nz = struct.unpack_from('<3h', src, 42)
off = int(struct.unpack_from('<f', src, 108)[0])
dt = struct.unpack_from('<h', src, 70)[0]
assert dt == 16, dt
data = array.array('f'); data.frombytes(src[off:off + nx*ny*nz*4])
srow = [struct.unpack_from('<4f', src, 280 + 16*r) for r in range(3)]
# target: 512x512x72 at 0.5x0.5x2 mm, same centre and axes (RAS diag -1,-1,+1 like the source)
NX, NY, NZ = 512, 512, 72
sp = (0.5, 0.5, 2.0)
cx = [srow[a][3] + srow[a][a] * ( (nx, ny, nz)[a] - 1) / 2 for a in range(3)]
org = [cx[a] - (srow[a][a] / abs(srow[a][a])) * sp[a] * ((NX, NY, NZ)[a] - 1) / 2 for a in range(3)]
def imap(n, N, a):
    s = srow[a][a]; out = []
    for t in range(N):
        w = org[a] + (s / abs(s)) * sp[a] * t
        i = round((w - srow[a][3]) / s)
        out.append(i if 0 <= i < n else -1)
    return out
mi, mj, mk = imap(nx, NX, 0), imap(ny, NY, 1), imap(nz, NZ, 2)
h = bytearray(352)
struct.pack_into('<i', h, 0, 348)
struct.pack_into('<8h', h, 40, 3, NX, NY, NZ, 1, 1, 1, 1)
struct.pack_into('<hh', h, 70, 16, 32)
struct.pack_into('<4f', h, 76, 1, *sp)
struct.pack_into('<f', h, 108, 352)
struct.pack_into('<f', h, 112, 1.0)
struct.pack_into('<hh', h, 252, 0, 1)  # qform 0, sform 1
for r in range(3):
    row = [0.0]*4; row[r] = (srow[r][r]/abs(srow[r][r]))*sp[r]; row[3] = org[r]
    struct.pack_into('<4f', h, 280 + 16*r, *row)
h[344:348] = b'n+1\0'
with open(sys.argv[2], 'wb') as f:
    f.write(h)
    zero = array.array('f', [0.0]*NX)
    for k in range(NZ):
        for j in range(NY):
            if mk[k] < 0 or mj[j] < 0:
                f.write(zero.tobytes()); continue
            base = (mk[k]*ny + mj[j])*nx
            row = array.array('f', [data[base+i] if i >= 0 else 0.0 for i in mi])
            f.write(row.tobytes())
