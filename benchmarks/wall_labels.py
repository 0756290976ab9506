"""Wall-mesh vertices next to anatomy that is not colon: per results folder, how many vertices have
a bone, metal, bladder, table, padding, stomach-gas or small-bowel-gas voxel (the phantom's
labels) in their 3 x 3 x 3 voxel neighbourhood.

python benchmarks/wall_labels.py COHORTS_ROOT NAME/out [NAME/out ...]

(the stores of NAME/out are read from COHORTS_ROOT/NAME/data/<dataset>.zarr)
"""

import glob
import sys
from pathlib import Path

import numpy as np

from ctc_cad.storage.volume import open_labels, read_attrs
from ctc_cad.tasks import phantom as ph

BAD = {
    k: ph.LABELS[k]
    for k in ("bone", "metal", "bladder", "table", "fov_padding", "stomach_gas", "small_bowel_gas")
}
for out in sys.argv[2:]:
    tot = {k: 0 for k in BAD}
    nv = 0
    for mesh in sorted(glob.glob(f"{out}/*/mesh.npz")):
        d = Path(mesh).parent.name
        store = f"{sys.argv[1]}/{Path(out).parent.name}/data/{d}.zarr"
        a = read_attrs(store)
        lab = np.asarray(open_labels(store))
        v = np.load(mesh)["verts"]
        idx = np.rint((v - np.asarray(a["origin"])) / np.asarray(a["spacing"])).astype(int)
        hit = {k: np.zeros(len(v), bool) for k in BAD}
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    j = np.clip(idx + [dz, dy, dx], 0, np.array(lab.shape) - 1)
                    l = lab[j[:, 0], j[:, 1], j[:, 2]]
                    for k, code in BAD.items():
                        hit[k] |= l == code
        nv += len(v)
        for k in BAD:
            tot[k] += int(hit[k].sum())
    print(out, "vertices", nv, {k: v for k, v in tot.items()})
