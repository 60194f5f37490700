"""Run seeds of the image-level calibration (tests/test_calibration_images.py) in chunks and merge.

    python tests/_calibration_chunk.py run OUT.jsonl FIRST STOP [--nodes]   # seeds FIRST..STOP-1
    python tests/_calibration_chunk.py merge OUT.jsonl [MORE.jsonl ...] [--seeds FIRST STOP]
                                                                            # the test's figures

``--seeds`` merges seeds FIRST..STOP-1 only (files may hold seeds picked after the fact, as
the outliers 62-75 of the README's table, which must not enter the figures).
``--nodes`` fits at the grid nodes (the average's centroids dropped: the fit before issue 14).
Each seed is one JSON line, appended as soon as it is done, so a stopped run keeps its seeds.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import test_calibration_images as cal  # noqa: E402


def main(argv):
    if argv[0] == "run":
        out, first, stop = argv[1], int(argv[2]), int(argv[3])
        setup = cal._setup()
        for seed in range(first, stop):
            r = cal.seed_result(seed, setup, at_centroids="--nodes" not in argv)
            with open(out, "a") as f:
                f.write(json.dumps(r) + "\n")
            print(r, flush=True)
    elif argv[0] == "merge":
        results, paths, keep = {}, list(argv[1:]), None
        if "--seeds" in paths:
            k = paths.index("--seeds")
            keep = range(int(paths[k + 1]), int(paths[k + 2]))
            del paths[k:k + 3]
        for path in paths:
            for line in open(path):
                r = json.loads(line)
                if keep is None or r["seed"] in keep:
                    results[r["seed"]] = r
        cal.summarise([results[k] for k in sorted(results)])
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
