"""Deployment: a fitted tree -> the numpy-only ``emu_controller`` package (wheel included)."""

from .export import export_controller, wheel_path

__all__ = ["export_controller", "wheel_path"]
