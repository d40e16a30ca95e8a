"""Online localization of one image: crop -> features -> 2D-3D matches -> PnP, and bundle-only detection."""

from onepose.localization.localizer import LocalizationResult, LocalizeConfig, Localizer

__all__ = ["LocalizationResult", "LocalizeConfig", "Localizer"]
