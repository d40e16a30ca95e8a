"""Synthetic scans and videos rendered offscreen: tools for tests, training and demos, not for serving."""
