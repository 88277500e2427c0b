"""The one error type of eval_eth3d (kept separate from xrefine_sfm so the evaluator stands alone)."""


class EvalError(RuntimeError):
    """A user-facing error: one line that names the file and the problem."""
