"""tslearn's DTW for pairs of sequences: reads [{"x": [[...]], "y": [[...]], "radius": r|null}]
on stdin, prints the list of distances."""
import json
import sys

import numpy as np
from tslearn.metrics import dtw

out = []
for case in json.load(sys.stdin):
    x, y = np.asarray(case["x"], dtype=np.float64), np.asarray(case["y"], dtype=np.float64)
    if case["radius"] is None:
        out.append(float(dtw(x, y)))
    else:
        out.append(float(dtw(x, y, global_constraint="sakoe_chiba", sakoe_chiba_radius=case["radius"])))
json.dump(out, sys.stdout)
