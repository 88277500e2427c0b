"""The XRefine network: its layers, weights, patches and batched inference."""

# The two heads the weights come with: "second" refines only the second keypoint (towards a fixed reference),
# "two-view" moves both. Here rather than in model.py so that option parsing needs no torch.
HEADS = ("second", "two-view")
