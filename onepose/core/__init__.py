"""Data every pipeline step shares: posed sequences, pose geometry, the bundle file format, stage timings."""
