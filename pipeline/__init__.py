"""OpenGaFF pipeline library: everything the stages share (no stage logic lives here)."""

__version__ = "0.1.0"
