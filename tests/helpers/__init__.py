"""Shared test code, imported as ``tests.helpers.<module>``: test modules never import each other."""
