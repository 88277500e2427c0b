"""Training XRefine from scratch on synthetic data (``xrefine-sfm train``).

Data is made offline into a cache (rendered scenes and homographic warps of photographs -> 11x11 patch pairs
with exact targets); training then only gathers patches from memory.
"""
