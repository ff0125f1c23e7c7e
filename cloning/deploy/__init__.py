"""Deployment: a fitted tree or MLP -> the numpy-only ``emu_controller`` package (wheel included),
its README and model card (`cloning.deploy.contract`)."""

from .export import describe_package, export_controller, share_wheels, wheel_path, write_model_card

__all__ = ["describe_package", "export_controller", "share_wheels", "wheel_path", "write_model_card"]
