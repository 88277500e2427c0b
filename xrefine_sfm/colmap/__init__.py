"""COLMAP databases (read, written atomically) and hloc feature/match files: the only code that opens them."""
