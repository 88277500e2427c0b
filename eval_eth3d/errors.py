"""The one error type of eval_eth3d (kept separate from xrefine_sfm so the evaluator stands alone)."""


class EvalError(RuntimeError):
    """A user-facing error: one line that names the file and the problem.

    ``exit_code`` is what ``python -m eval_eth3d`` exits with, as ETH3D's program does: 1 for a failure,
    2 for an unreadable reconstruction. (``xrefine-sfm eval-eth3d`` exits 2 for every error, as its other
    subcommands do.)
    """

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code
