"""The onboard numeric core: one definition for numpy and jax.numpy, shipped in the
exported controller package byte for byte (`cloning.deploy.export`).

Imports only the standard library, numpy and its sibling modules (relatively), so the
robot needs numpy alone; JAX is reached only through `array_api` when an array is a JAX
array. A layering test (tests/test_layering.py) holds this.
"""

from .features import FeatureParams, block_patterns_spec, height_patch_spec, paper_both_spec, planes_deviations_spec
from .policy_net import PolicyNet, net_proba
from .stuck import StuckParams, stuck_init, stuck_penalty, stuck_update
from .tree import Tree, predict_proba, to_text
from .world_model import WorldModelParams

__all__ = ["FeatureParams", "block_patterns_spec", "planes_deviations_spec", "height_patch_spec", "paper_both_spec",
           "PolicyNet", "net_proba", "StuckParams", "stuck_init",
           "stuck_penalty", "stuck_update", "Tree", "predict_proba", "to_text", "WorldModelParams"]
