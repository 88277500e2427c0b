"""The ETH3D triangulation benchmark (PixSfM protocol) with and without XRefine: `xrefine-sfm eth3d`.

    python pipelines/eth3d_triangulation.py --dataset-root datasets/ETH3D --refine none,xrefine \
        --weights ../shared/reference/weights/xrefine_small_general_adjust_only_second_keypoint.pth
"""

import sys

from xrefine_sfm.cli import main

if __name__ == "__main__":
    sys.exit(main(["eth3d", *sys.argv[1:]]))
