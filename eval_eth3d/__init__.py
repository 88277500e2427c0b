"""ETH3D multi-view evaluation (accuracy / completeness against laser scans).

Independent of xrefine_sfm: `python -m eval_eth3d` is a drop-in for ETH3D's official evaluation program.
"""

from .accuracy import PointLabel
from .errors import EvalError
from .evaluate import EvaluationResult, evaluate, f1_scores
from .inputs import Scan, load_reconstruction, load_scans
from .mlp import MeshEntry, read_mlp
from .ply import PlyPoints, read_ply, write_ply

__all__ = [
    "EvalError",
    "EvaluationResult",
    "MeshEntry",
    "PlyPoints",
    "PointLabel",
    "Scan",
    "evaluate",
    "f1_scores",
    "load_reconstruction",
    "load_scans",
    "read_mlp",
    "read_ply",
    "write_ply",
]
