"""Synthetic scans and videos rendered offscreen: tools for tests, GATs training and demos, never needed to serve."""
