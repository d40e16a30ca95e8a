"""Local features (XFeat, SIFT, ALIKED), their 2D-2D matching and VLAD retrieval."""
