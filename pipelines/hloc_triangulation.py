"""hloc's known-pose triangulation on pycolmap 4.2.1, optionally refined first: `xrefine-sfm triangulate-hloc`.

    python pipelines/hloc_triangulation.py --sfm-dir out/ --reference-model sparse/ --image-dir images/ \
        --pairs pairs.txt --features features.h5 --matches matches.h5 [--refine --weights W.pth]
"""

import sys

from xrefine_sfm.cli import main

if __name__ == "__main__":
    sys.exit(main(["triangulate-hloc", *sys.argv[1:]]))
