"""Metrics, reports and the runs behind `onepose eval` and `onepose demo` (tools, not needed to serve)."""
