"""piezo-studio: design studio for hysteresis compensation of piezoelectric nanopositioners."""

__version__ = "0.1.0"
