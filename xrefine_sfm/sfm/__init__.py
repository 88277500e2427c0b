"""Structure-from-motion steps around the refinement: features, matching, triangulation, reconstruction tracks."""
