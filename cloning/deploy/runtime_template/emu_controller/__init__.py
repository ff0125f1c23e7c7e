"""emu_controller: the exported onboard controller of the Emu robot (numpy only).

    from emu_controller import Controller
    ctl = Controller.load()            # the model file shipped in this package
    d = ctl.act(frame)                 # frame: range (144, 176) m, attitude (3,), pose (3,), goal (3,)
    d.action, d.action_name, d.proba, d.rules_fired, d.penalty

The model is a decision tree or a small network (``ctl.kind``: "tree" or "mlp"; a network's
decisions have no ``rules_fired``). The feature pipeline (world_model, features, array_api),
the tree evaluator (tree), the network's forward pass (policy_net), the Robot Stuck rule
(stuck) and the sensor geometry (sensors) are verbatim copies of the modules of the training
stack, made at export time (only their imports were made relative).
"""

from .runtime import (
                      SCHEMA,
                      SCHEMA_VERSION,
                      Controller,
                      Decision,
                      FrameError,
                      ModelFileError,
                      check_payload,
                      load_model_file,
                      model_kind,
                      model_path,
)

__all__ = ["Controller", "Decision", "FrameError", "ModelFileError", "SCHEMA", "SCHEMA_VERSION",
           "check_payload", "load_model_file", "model_kind", "model_path"]
__version__ = "@VERSION@"
