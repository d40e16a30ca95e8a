"""Data every pipeline step shares: posed sequences, pose geometry and the bundle file format."""
