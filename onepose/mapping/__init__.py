"""Offline mapping: a posed scan -> object crops -> features -> pairs -> verified tracks -> an SfM bundle."""

from onepose.mapping.build import MappingConfig, build_bundle

__all__ = ["MappingConfig", "build_bundle"]
