"""The refinement engine: tracks, references, patches through the network, refined keypoints written back."""
