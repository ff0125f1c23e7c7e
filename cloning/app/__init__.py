"""Applications at the end of the data flow: the pipeline (`run_pipeline`) and the ``emu``
command (`cloning.app.cli`). They may import every package."""

from .pipeline import PipelineConfig, run_pipeline

__all__ = ["PipelineConfig", "run_pipeline"]
