"""The XRefine network: its layers, weights, patches and batched inference."""
